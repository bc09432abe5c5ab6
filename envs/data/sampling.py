"""Loading and sampling demonstration datasets: ``load_demos`` opens a folder written by ``storage.DemoWriter`` as a
TorchRL ``TensorDictReplayBuffer`` with task-uniform sampling and PerAct's SE(3) augmentation at sample time."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import RandomSampler, Sampler

from .. import keys as K
from ..geometry import (
    SCENE_BOUNDS,
    canonical_grasp,
    discrete_euler_to_quat,
    in_bounds,
    quat_multiply,
    quat_to_discrete_euler,
    tool_x_world_x,
)
from ..keys import EPISODE_ID, INSTRUCTION_ID, IS_KEYFRAME, ROT_BINS
from .storage import INSTRUCTIONS, METADATA, SEMANTICS, DatasetError, open_storage, read_metadata, task_ids


class TaskUniformSampler(Sampler):
    """Samples tasks in equal proportion (PerAct ``task_uniform``), then rows uniformly within the task.

    A batch of size B holds ``B // T`` rows of each of the T tasks (the remainder goes to random tasks).
    """

    def __init__(self, task_ids: torch.Tensor, generator: torch.Generator | None = None):
        super().__init__()
        self.generator = generator
        ids = task_ids.reshape(-1).long()
        self.tasks = torch.unique(ids)
        self.rows_per_task = [torch.nonzero(ids == t).reshape(-1) for t in self.tasks]

    def sample(self, storage, batch_size: int):
        T = len(self.tasks)
        per = batch_size // T
        counts = torch.full((T,), per, dtype=torch.long)
        extra = torch.randperm(T, generator=self.generator)[: batch_size - per * T]
        counts[extra] += 1
        idx = []
        for rows, c in zip(self.rows_per_task, counts.tolist(), strict=True):
            if c:
                idx.append(rows[torch.randint(len(rows), (c,), generator=self.generator)])
        index = torch.cat(idx)
        return index[torch.randperm(len(index), generator=self.generator)], {}

    def _empty(self):
        pass

    def dumps(self, path):
        pass

    def loads(self, path):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, state_dict):
        pass


@dataclass
class SE3AugmentationConfig:
    """PerAct's SE(3) augmentation (``voxel/augmentation.py``): translation up to ``xyz_fraction`` of the bounds
    range per axis, yaw up to ``yaw_deg`` in ``yaw_step_deg`` steps, about the keyframe gripper position."""

    xyz_fraction: tuple[float, float, float] = (0.125, 0.125, 0.125)
    yaw_deg: float = 45.0
    yaw_step_deg: float = 5.0
    bounds: tuple[float, ...] = SCENE_BOUNDS
    max_tries: int = 100
    # Our experts canonicalize parallel-jaw yaws (``geometry.canonical_grasp``: of the two grasps pi apart about
    # the tool axis, the one with tool x toward world +x), so a label's yaw never leaves (-90, 90) degrees. PerAct's
    # augmentation turns the label with the scene and leaves it uncanonical: an augmented row at yaw 95 degrees
    # looks like a real scene the expert labels at -85 (12.5% of rows under +-45 degrees for labels spread over the
    # half circle). True (or "task"): re-canonicalize the turned label, for the tasks whose every stored label is
    # canonical. "open": also the rows observed with the hand open (nothing held, so the two grasps are one) of the
    # tasks whose every such label is canonical: drag's, tap's and wine's approach rows (experiments CY-1).
    canonical_yaw: bool | str = False

    def __post_init__(self):
        if not 0.0 <= self.yaw_deg <= 180.0:
            raise ValueError("SE(3) augmentation yaw_deg (train.se3_yaw_deg) must be in [0, 180] degrees, "
                             f"got {self.yaw_deg}")
        if self.yaw_step_deg <= 0.0:
            raise ValueError(f"SE(3) augmentation yaw_step_deg must be > 0 degrees, got {self.yaw_step_deg}")
        if self.canonical_yaw not in (False, True, "task", "open"):
            raise ValueError("SE(3) augmentation canonical_yaw (train.se3_canonical_yaw) must be false, true / 'task' "
                             f"or 'open', got {self.canonical_yaw!r}")


class SE3Augmentation:
    """Sample-time transform: perturbs every 3D quantity of a batch and recomputes the action labels.

    The perturbation ``T = Trans(p + t) Rz(yaw) Trans(-p)`` (``p`` the action position) is applied to camera and
    neural-field extrinsics (so back-projected point clouds move with it), the TCP pose and the action pose.
    Labels (rotation bins) are recomputed from the perturbed pose; a sample is retried while the perturbed action
    leaves the bounds (after ``max_tries`` it is left unperturbed). ``canonical_task_ids``: the tasks whose turned
    action quaternion is flipped back to the canonical one of its symmetric pair (``SE3AugmentationConfig
    .canonical_yaw``; the TCP pose, a measured state, is not flipped); ``canonical_open_task_ids``: the tasks whose
    rows observed with the hand open (proprio's gripper_open) are flipped so.
    """

    def __init__(self, config: SE3AugmentationConfig | None = None, generator: torch.Generator | None = None,
                 canonical_task_ids: torch.Tensor | None = None, canonical_open_task_ids: torch.Tensor | None = None):
        self.config = config or SE3AugmentationConfig()
        self.generator = generator
        self.canonical_task_ids = canonical_task_ids
        self.canonical_open_task_ids = canonical_open_task_ids

    def perturbations(self, positions: np.ndarray) -> np.ndarray:
        """One 4x4 world transform per action position (batch ``[B, 3]`` -> ``[B, 4, 4]``)."""
        c = self.config
        b = np.asarray(c.bounds, dtype=np.float64)
        span = (b[3:] - b[:3]) * np.asarray(c.xyz_fraction)
        steps = int(round(c.yaw_deg / c.yaw_step_deg))
        out = np.tile(np.eye(4), (len(positions), 1, 1))
        for i, p in enumerate(positions):
            for _ in range(c.max_tries):
                u = torch.rand(3, generator=self.generator).double().numpy() * 2.0 - 1.0
                t = span * u
                k = int(torch.randint(-steps, steps + 1, (1,), generator=self.generator))
                if bool(in_bounds(p + t, b)):
                    yaw = np.radians(k * c.yaw_step_deg)
                    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
                    out[i, :3, :3] = R
                    out[i, :3, 3] = p + t - R @ p
                    break
        return out

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        return self.apply(batch, self.perturbations(batch[K.ACTION, K.POSITION].double().numpy().reshape(-1, 3)))

    def apply(self, batch: TensorDictBase, T: np.ndarray) -> TensorDictBase:
        """Move every 3D quantity of ``batch`` by its row's world transform ``T`` (``[B, 4, 4]``)."""
        Tt = torch.from_numpy(T).float()
        B = len(T)
        R, t = Tt[:, :3, :3], Tt[:, :3, 3]
        yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
        q_yaw = np.stack([np.cos(yaw / 2), np.zeros(B), np.zeros(B), np.sin(yaw / 2)], axis=-1)

        def move_pose(p, q):
            p2 = (R @ p.unsqueeze(-1)).squeeze(-1) + t
            q2 = torch.from_numpy(quat_multiply(q_yaw, q.double().numpy())).float()
            q2 = torch.where(q2[:, :1] < 0, -q2, q2)
            return p2, q2

        p2, q2 = move_pose(batch[K.ACTION, K.POSITION].float(), batch[K.ACTION, K.QUATERNION])
        task = batch[K.TASK_ID].reshape(-1)
        canon = torch.zeros(B, dtype=torch.bool)
        if self.canonical_task_ids is not None:
            canon |= torch.isin(task, self.canonical_task_ids)
        if self.canonical_open_task_ids is not None:
            canon |= torch.isin(task, self.canonical_open_task_ids) & hand_open(batch)
        if bool(canon.any()):
            q2[canon] = torch.from_numpy(canonical_grasp(q2[canon])).float()
        batch[K.ACTION, K.POSITION] = p2
        batch[K.ACTION, K.QUATERNION] = q2
        batch[K.ACTION, ROT_BINS] = torch.from_numpy(quat_to_discrete_euler(q2.double().numpy()))
        ee = batch[K.EE_POSE]
        ep, eq = move_pose(ee[:, :3].float(), ee[:, 3:])
        batch[K.EE_POSE] = torch.cat([ep, eq], dim=-1)
        for cam in batch[K.CAMERAS].keys():
            batch[K.CAMERAS, cam, K.EXTRINSICS] = Tt @ batch[K.CAMERAS, cam, K.EXTRINSICS]
        if K.NERF in batch.keys():
            batch[K.NERF, K.EXTRINSICS] = Tt[:, None] @ batch[K.NERF, K.EXTRINSICS]
        batch["se3_perturbation"] = Tt
        return batch


def hand_open(data: TensorDictBase) -> torch.Tensor:
    """``[N]`` bool: the row's observed gripper is open (proprio's first entry, PerAct's low-dim gripper_open)."""
    return data[K.PROPRIO].reshape(-1, data[K.PROPRIO].shape[-1])[:, 0] > 0.5


def canonical_yaw_tasks(data: TensorDictBase, tol: float = 1e-4, open_only: bool = False) -> torch.Tensor:
    """The task ids whose every row's action quaternion is canonical (tool x toward world +x, within ``tol``): the
    tasks an expert labelled with ``canonical_grasp``. A task with rows on the other side is left out: tap's turn
    keyframes leave the half circle (measured: tool x down to -0.25 of world x), and flipping one would turn the
    lever the other way; the drawer's grasp is left uncanonical by construction (``symmetric=False``).
    ``open_only``: judged on the rows observed with the hand open only (before a grasp the two grasps pi apart are
    one; once something is held, the turn that follows depends on which was taken)."""
    ids = data[K.TASK_ID].reshape(-1)
    bad = torch.from_numpy(tool_x_world_x(data[K.ACTION, K.QUATERNION].reshape(-1, 4)) < -tol)
    if open_only:
        rows = hand_open(data)
        ids, bad = ids[rows], bad[rows]
    return torch.tensor(sorted(set(ids.tolist()) - set(ids[bad].tolist())), dtype=ids.dtype)


class InstructionText:
    """Sample-time transform: the instruction text of every row (``instruction``, a ``NonTensorStack`` of str) from
    its stored ``instruction_id``, so a sampled batch carries what a language-conditioned policy reads (the memmap
    storage keeps ids only)."""

    def __init__(self, instructions: list[str]):
        self.instructions = list(instructions)

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        ids = batch.get(INSTRUCTION_ID).reshape(-1).tolist()
        batch.set(K.INSTRUCTION, [self.instructions[i] for i in ids])
        return batch


class _Chain:
    """Apply sample-time transforms in order (a plain callable, as ``TensorDictReplayBuffer(transform=...)`` takes)."""

    def __init__(self, *transforms):
        self.transforms = [t for t in transforms if t is not None]

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        for t in self.transforms:
            batch = t(batch)
        return batch


def rotation_bins_to_quaternion(bins: torch.Tensor) -> torch.Tensor:
    """Label bins ``[B, 3]`` back to quaternions (wxyz), PerAct's inverse discretization."""
    return torch.from_numpy(discrete_euler_to_quat(bins.numpy())).float()


class DemoDataset:
    """An opened dataset: metadata, vocabularies, memory-mapped rows and a ready-to-sample replay buffer."""

    def __init__(self, root, meta, data, buffer, instructions, semantics, sampler=None, augmentation=None):
        self.root, self.meta, self.data, self.buffer = root, meta, data, buffer
        self.instructions: list[str] = instructions
        self.semantic_labels: list[str] = semantics
        self.sampler, self.augmentation = sampler, augmentation

    def __len__(self) -> int:
        # the rows selected (tasks, keyframes, episodes), not the folder's: a folder may hold more demos than a run
        # trains on (a 20-demo run's folder opened for 10, a probe's held-out demos)
        return len(self.data)

    def instruction(self, instruction_id: int) -> str:
        return self.instructions[int(instruction_id)]

    @property
    def task_names(self) -> dict[int, str]:
        """``task_id`` -> task name (our registry's, or the import's for tasks outside it)."""
        return {i: t for t, i in task_ids(self.meta).items()}

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        return self.buffer.sample(batch_size)

    def sample_shard(self, rank: int, world_size: int, batch_size: int | None = None) -> TensorDictBase:
        """Rank ``rank``'s share of a global batch of ``batch_size`` rows (data-parallel training).

        Every rank draws the same global indices and SE(3) perturbations from an identically seeded generator (a
        few numbers per row, like ``DistributedSampler``'s shared permutation) but reads and augments only its own
        contiguous ``batch_size / world_size`` rows from the memory-mapped storage. Concatenating the shards of all
        ranks gives exactly ``sample(batch_size)`` of a one-process run with the same seed (tested), so a
        P-process run computes the same training step as one process on the global batch."""
        B = int(batch_size or self.buffer._batch_size)
        if world_size < 1 or not 0 <= rank < world_size or B % world_size:
            raise ValueError(f"batch_size {B} must split evenly over world_size {world_size} (rank {rank})")
        if world_size == 1:
            return self.sample(B)
        index, _ = self.sampler.sample(self.buffer._storage, B)
        lo, hi = rank * B // world_size, (rank + 1) * B // world_size
        T = None
        if self.augmentation is not None:
            positions = self.data[K.ACTION, K.POSITION][index].double().numpy().reshape(-1, 3)
            T = self.augmentation.perturbations(positions)[lo:hi]
        local = index[lo:hi]
        batch = self.data[local].clone()
        batch = InstructionText(self.instructions)(batch)
        if T is not None:
            batch = self.augmentation.apply(batch, T)
        batch.set("index", local)
        return batch


def load_demos(root: str | os.PathLike, *, batch_size: int | None = None, task_uniform: bool = True,
               se3_augmentation: SE3AugmentationConfig | bool | None = None, tasks: list[str] | None = None,
               keyframes_only: bool = False, seed: int | None = None, verify: bool = True,
               episodes: range | list[int] | None = None) -> DemoDataset:
    """Open ``root`` as a :class:`DemoDataset` whose ``.buffer`` is a ``TensorDictReplayBuffer`` ready to sample.

    Args:
        batch_size: default batch size of ``buffer.sample()``.
        task_uniform: every batch holds the tasks in equal proportion (PerAct ``task_uniform``).
        se3_augmentation: PerAct SE(3) augmentation at sample time (``True`` for the defaults).
        tasks: restrict to these task names (default: all tasks of the dataset).
        keyframes_only: drop PerAct demo-augmentation rows.
        episodes: keep only the demos whose per-task index (``Episode.index``, the ``i`` of
            ``episode_seeds(seed, task, n)[i]``) is in this collection, e.g. ``range(10)`` for training and
            ``range(10, 15)`` for a held-out split.
        seed: seed of the sampler and augmentation generator.
        verify: check per-field checksums of the committed rows (reads the whole dataset once).
    """
    root = Path(root)
    meta = read_metadata(root)
    for f in (INSTRUCTIONS, SEMANTICS):
        if not (root / f).exists():
            raise DatasetError(f"{root / f}: missing vocabulary file")
    instructions = json.loads((root / INSTRUCTIONS).read_text())
    semantics = json.loads((root / SEMANTICS).read_text())
    if meta.committed_rows == 0:
        raise DatasetError(f"{root / METADATA}: the dataset has no committed demos")
    data = open_storage(root, meta, verify)[: meta.committed_rows]
    if max(int(data[INSTRUCTION_ID].max()), 0) >= len(instructions):
        raise DatasetError(f"{root / INSTRUCTIONS}: has {len(instructions)} entries but rows use larger ids")
    mask = torch.ones(len(data), dtype=torch.bool)
    if tasks is not None:
        table = task_ids(meta)
        unknown = sorted(set(tasks) - set(table))
        if unknown:
            raise DatasetError(f"{root}: has no demos of tasks {unknown}; it holds {sorted(table)}")
        wanted = torch.tensor([table[t] for t in tasks])
        mask &= torch.isin(data[K.TASK_ID].reshape(-1), wanted)
    if keyframes_only:
        mask &= data[IS_KEYFRAME].reshape(-1)
    if episodes is not None:
        keep = {e.episode_id for e in meta.episodes if e.index in set(episodes)}
        mask &= torch.isin(data[EPISODE_ID].reshape(-1), torch.tensor(sorted(keep), dtype=torch.int64))
    if not bool(mask.all()):
        data = data[mask]  # copies the selected rows into memory
    if len(data) == 0:
        raise DatasetError(f"{root}: no rows left after selecting tasks={tasks} keyframes_only={keyframes_only} "
                           f"episodes={episodes}")
    generator = torch.Generator().manual_seed(seed) if seed is not None else None
    sampler = TaskUniformSampler(data[K.TASK_ID], generator) if task_uniform else RandomSampler()
    augmentation = None
    if se3_augmentation:
        cfg = se3_augmentation if isinstance(se3_augmentation, SE3AugmentationConfig) else None
        canonical = canonical_yaw_tasks(data) if cfg is not None and cfg.canonical_yaw else None
        canonical_open = canonical_yaw_tasks(data, open_only=True) if cfg is not None and cfg.canonical_yaw == "open" \
            else None
        augmentation = SE3Augmentation(cfg, generator, canonical, canonical_open)
    # every sample carries its instruction text, so a batch is a complete policy/loss input
    buffer = TensorDictReplayBuffer(storage=TensorStorage(data), sampler=sampler, batch_size=batch_size,
                                    transform=_Chain(InstructionText(instructions), augmentation),
                                    generator=generator)
    return DemoDataset(root, meta, data, buffer, instructions, semantics, sampler, augmentation)
