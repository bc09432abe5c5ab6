"""Vocabulary whitening of sentence embeddings: the instruction's variation-specific part made as large as its task.

Why: two variations of one task ("turn left tap" / "turn right tap") have MiniLM embeddings whose difference is
0.18-0.75 of their length, and after the FiLM condition ``MLP(lang, proprio)`` of a trained ten-task policy a tenth
to a half of that is left: the policy moves its prediction by < 1 cm under the other instruction on 52-100% of the
keyframes of seven of the eight multi-variation tasks (``docs/experiments.md`` section 8). The embedding's large
common part (what every instruction of a task, or every instruction, shares) dominates its first linear layer.
Whitening the embedding over the training vocabulary (the distinct instruction strings of the dataset) preconditions
that layer: every direction in which the vocabulary's strings differ gets comparable variance, so "left" against
"right" reaches the condition at the scale of "tap" against "fridge".

``forward(x_BL) = (x_BL - mean_L) @ W_LL`` with ``W = U diag(s) U^T`` from the eigendecomposition of the vocabulary's
covariance: ``s_i = 1 / sqrt(lambda_i + eps)`` on the directions the vocabulary spans, ``eps = shrink * mean(lambda)``
(``shrink`` pulls the spectrum towards uniform scaling: 0 is full whitening, which maps the ``N`` strings to a regular
simplex and forgets how similar their sentences are; large values approach a plain rescaling), and
``1 / sqrt(mean(lambda) + eps)`` on the directions it does not span, so an instruction the vocabulary never held keeps
its new components at the average direction's scale rather than having them erased or blown up. The statistics are
buffers: they travel in the checkpoint and are never trained. Before :meth:`fit` the module is the identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class VocabularyWhiteningConfig:
    """Args:
    dim: embedding size ``L`` (MiniLM 384).
    shrink: ``eps / mean(lambda)``, >= 0 (0: full whitening).
    """

    dim: int = 384
    shrink: float = 0.1

    def __post_init__(self):
        if not isinstance(self.dim, int) or self.dim < 1:
            raise ValueError(f"dim must be an int >= 1, got {self.dim!r}")
        if not (isinstance(self.shrink, (int, float)) and self.shrink >= 0):
            raise ValueError(f"shrink must be a number >= 0, got {self.shrink!r}")


class VocabularyWhitening(nn.Module):
    """``[B, L] -> [B, L]`` affine map fitted to a vocabulary of embeddings (see the module docstring)."""

    def __init__(self, cfg: VocabularyWhiteningConfig):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("mean_L", torch.zeros(cfg.dim))
        self.register_buffer("W_LL", torch.eye(cfg.dim))
        # number of strings the statistics were fitted on (0: not fitted, the identity); saved for inspection
        self.register_buffer("fitted_on", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def fit(self, embeddings_NL: torch.Tensor) -> VocabularyWhitening:
        """Fit the mean and the whitening matrix on the ``N`` distinct embeddings of the training vocabulary."""
        E = torch.as_tensor(embeddings_NL)
        if E.ndim != 2 or E.shape[1] != self.cfg.dim:
            raise ValueError(f"embeddings must be [N, {self.cfg.dim}], got shape {tuple(E.shape)}")
        if E.shape[0] < 1 or not torch.isfinite(E).all():
            raise ValueError(f"need at least one finite embedding to fit, got shape {tuple(E.shape)}")
        E = torch.unique(E.double(), dim=0)  # the vocabulary, not its frequencies
        mean = E.mean(0)
        X = E - mean
        lam, U = torch.linalg.eigh(X.T @ X / E.shape[0])
        span = lam > lam.max().clamp_min(0) * 1e-6 if E.shape[0] > 1 else torch.zeros_like(lam, dtype=torch.bool)
        if span.any():
            mean_lam = lam[span].mean()
            eps = self.cfg.shrink * mean_lam
            s = torch.full_like(lam, float((mean_lam + eps).rsqrt()))
            s[span] = (lam[span] + eps).rsqrt()
            W = U @ torch.diag(s) @ U.T
        else:  # one string: nothing to whiten, only the common part is removed
            W = torch.eye(self.cfg.dim, dtype=torch.float64)
        self.mean_L.copy_(mean.float())
        self.W_LL.copy_(W.float())
        self.fitted_on.fill_(int(E.shape[0]))
        return self

    def forward(self, x_BL: torch.Tensor) -> torch.Tensor:
        if x_BL.shape[-1] != self.cfg.dim:
            raise ValueError(f"expected embeddings of size {self.cfg.dim} in the last dim, got {tuple(x_BL.shape)}")
        return (x_BL - self.mean_L) @ self.W_LL
