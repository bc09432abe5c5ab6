"""Fourier features of PerAct's time input: which step of a task the policy is at, as a signal a layer can read.

Why: PerAct's low-dim state ends with the time ``t = (1 - k / (K - 1)) * 2 - 1`` of keyframe ``k`` out of the episode's
budget ``K`` (25 here, as in RLBench evaluation), so two consecutive keyframes differ by ``2 / 24 = 0.083`` in one of
the four inputs next to a 384-d sentence embedding. Several tasks return to nearly the same observation at different
steps (sweep: the broom held at the grasp and lifted 5 cm above it; put_item_in_drawer: the arm at its home pose
before opening, before picking and before placing), and there the time is all that tells the steps apart. A ten-task
policy without the code missed such keyframes on its own training observations by 20-40 cm, landing on another step's
target (``docs/experiments.md`` section 10). Appending ``sin(2^j pi t), cos(2^j pi t)`` for ``j < octaves`` turns the
0.083 step into phase steps of up to ``2^(octaves-1) * 0.26`` rad (2.1 rad at 4 octaves): a binary-like code of the
step that the first linear layer separates at once. The raw ``t`` stays in place, so an encoding with 0 octaves is the
identity and the inputs of older checkpoints are unchanged. No parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class ProprioEncodingConfig:
    """Args:
    dim: size ``P`` of the low-dim state (PerAct: gripper open, two finger widths, time = 4).
    time_index: position of the time feature in it (PerAct: the last).
    time_octaves: number of frequencies ``2^j pi``, ``j = 0 .. time_octaves - 1`` (0: off, the identity).
    """

    dim: int = 4
    time_index: int = 3
    time_octaves: int = 0

    def __post_init__(self):
        if not isinstance(self.dim, int) or self.dim < 1:
            raise ValueError(f"dim must be an int >= 1, got {self.dim!r}")
        if not isinstance(self.time_index, int) or not -self.dim <= self.time_index < self.dim:
            raise ValueError(f"time_index must be an int in [{-self.dim}, {self.dim - 1}], got {self.time_index!r}")
        if not isinstance(self.time_octaves, int) or not 0 <= self.time_octaves <= 12:
            raise ValueError(f"time_octaves must be an int in [0, 12], got {self.time_octaves!r}")

    @property
    def out_dim(self) -> int:
        return self.dim + 2 * self.time_octaves


class ProprioEncoding(nn.Module):
    """``[B, P] -> [B, P + 2 * octaves]``: the state, then ``sin`` and ``cos`` of each octave of its time feature."""

    def __init__(self, cfg: ProprioEncodingConfig):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("freqs_F", math.pi * 2.0 ** torch.arange(cfg.time_octaves, dtype=torch.float32),
                             persistent=False)

    def forward(self, proprio_BP: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        if proprio_BP.ndim != 2 or proprio_BP.shape[-1] != cfg.dim:
            raise ValueError(f"proprio must be [B, {cfg.dim}], got {tuple(proprio_BP.shape)}")
        if not cfg.time_octaves:
            return proprio_BP
        phase_BF = proprio_BP[:, cfg.time_index, None] * self.freqs_F.to(proprio_BP.dtype)
        return torch.cat([proprio_BP, phase_BF.sin(), phase_BF.cos()], dim=-1)
