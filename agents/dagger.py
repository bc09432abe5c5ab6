"""DAgger: between phases of training, the current policy runs on fresh training scenes, the expert labels the
states still on its plan, and later batches mix those rows with the demos (``train.dagger``)."""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from nsactor.envs import keys as K
from nsactor.envs.data import collect_labelled_rollouts, read_metadata
from nsactor.envs.data.plan import PlanTolerance
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from .training import collection_config, load_policy, policy_source

DAGGER_FIRST_INDEX = 10_000  # DAgger scenes: episode indices from here on (demos use the first few hundred)


@dataclass(frozen=True)
class DaggerConfig:
    """``train.dagger``: between phases of training, the current policy runs on fresh training scenes and the
    expert labels every state still on its plan (``nsactor.envs.data.collect_labelled_rollouts``)."""

    rounds: int = 0  # 0: off
    episodes_per_task: int = 0  # policy rollouts per task and round (0: off)
    start: float = 0.5  # the first round runs after this fraction of training; the others evenly after it
    ratio: float = 0.5  # fraction of every batch drawn from the DAgger rows (once there are some)
    seeds_per_task: int = 1000  # training scenes reserved for DAgger per task (indices from DAGGER_FIRST_INDEX)
    tcp_m: float = PlanTolerance.tcp_m  # plan tolerances (their defaults are PlanTolerance's)
    tcp_deg: float = PlanTolerance.tcp_deg
    # off-plan states of tasks whose expert replans from the current state (Task.replan: slide) are relabelled with
    # the replanned expert's next keyframe; false: dropped, as for every other task (the default: relabelling did
    # not help at the probe's budget, docs/experiments.md P13-P16)
    replan: bool = False
    replan_limit: int = 0  # at most this many relabelled states per episode, the first ones off the plan (0: no limit)

    def __post_init__(self):
        if self.rounds < 0 or self.episodes_per_task < 0:
            raise ValueError(f"train.dagger.rounds and episodes_per_task must be >= 0, got {self.rounds}, "
                             f"{self.episodes_per_task}")
        if self.enabled and self.rounds * self.episodes_per_task > self.seeds_per_task:
            raise ValueError(f"train.dagger: {self.rounds} rounds x {self.episodes_per_task} episodes per task need "
                             f"{self.rounds * self.episodes_per_task} training scenes per task, but only "
                             f"seeds_per_task={self.seeds_per_task} are reserved; no training seeds left for the "
                             f"later rounds (lower rounds or episodes_per_task, or raise seeds_per_task)")
        if not isinstance(self.replan_limit, int) or self.replan_limit < 0:
            raise ValueError(f"train.dagger.replan_limit={self.replan_limit!r}: expected an int >= 0 (0: no limit)")
        if not 0.0 <= self.start < 1.0:
            raise ValueError(f"train.dagger.start={self.start!r}: expected a fraction of training in [0, 1)")
        if not 0.0 < self.ratio < 1.0:
            raise ValueError(f"train.dagger.ratio={self.ratio!r}: expected a batch fraction in (0, 1)")

    @property
    def enabled(self) -> bool:
        return self.rounds > 0 and self.episodes_per_task > 0

    @classmethod
    def of(cls, train_cfg: DictConfig) -> DaggerConfig:
        d = train_cfg.get("dagger") or {}
        d = OmegaConf.to_container(d, resolve=True) if isinstance(d, DictConfig) else dict(d)
        return cls(**d)

    def round_starts(self, total: float) -> list[float]:
        """When (in steps or seconds of ``total``) each round runs: at ``start``, then evenly up to the end."""
        if not self.enabled:
            return []
        return [total * (self.start + (1.0 - self.start) * r / self.rounds) for r in range(self.rounds)]


def run_dagger_round(dagger: DaggerConfig, round_index: int, checkpoint: Path, data_cfg: DictConfig,
                     tasks: list[str], seed: int, out: Path, settings: dict, progress: bool = True,
                     ray_address: str | None = None) -> dict:
    """One DAgger round: the policy of ``checkpoint`` on ``episodes_per_task`` fresh training scenes per task, the
    on-plan rows appended to the dataset at ``out`` (resumable, atomic per episode)."""
    cfg = collection_config(data_cfg, tasks, dagger.episodes_per_task, seed, out, settings, progress, ray_address)
    cfg = replace(cfg, first_index=DAGGER_FIRST_INDEX + round_index * dagger.episodes_per_task, round=round_index,
                  augment_every=0)
    engine = str(data_cfg.get("engine", "local"))
    factory = functools.partial(load_policy, policy_source(checkpoint, engine))
    stats = collect_labelled_rollouts(cfg, factory, PlanTolerance(tcp_m=dagger.tcp_m, tcp_deg=dagger.tcp_deg),
                                      replan=dagger.replan, replan_limit=dagger.replan_limit)
    # the round as the dataset holds it (a resumed round: the episodes of every attempt)
    meta = read_metadata(out)
    counts = meta.collection.get("rounds", {}).get(str(round_index), {})
    return {"round": round_index, "rows": sum(e.rows for e in meta.episodes if e.round == round_index),
            "episodes": int(counts.get("episodes", 0)), "policy_success": int(counts.get("successes", 0)),
            "on_plan_fraction": round(counts.get("on_plan", 0) / max(counts.get("observed", 0), 1), 4),
            "replanned_rows": int(counts.get("replanned", 0)),
            "seconds": round(stats.get("seconds", 0.0), 1)}


class MixedDataset:
    """Batches of two datasets in a fixed proportion: ``1 - ratio`` of every batch from ``primary`` (the demos),
    ``ratio`` from ``secondary`` (the DAgger rows). Same interface as ``DemoDataset`` for the training loop."""

    def __init__(self, primary, secondary, ratio: float):
        self.primary, self.secondary, self.ratio = primary, secondary, float(ratio)
        self.semantic_labels = primary.semantic_labels

    def __len__(self) -> int:
        return len(self.primary) + len(self.secondary)

    def split(self, batch_size: int, world_size: int = 1) -> tuple[int, int]:
        k = int(round(batch_size * self.ratio / world_size)) * world_size
        k = min(max(k, world_size), batch_size - world_size)
        return batch_size - k, k

    def sample_shard(self, rank: int, world_size: int, batch_size: int) -> TensorDictBase:
        a, b = self.split(batch_size, world_size)
        first = self.primary.sample_shard(rank, world_size, a)
        second = self.secondary.sample_shard(rank, world_size, b)
        k1, k2 = set(first.keys(True, True)), set(second.keys(True, True))
        batch = torch.cat([first.exclude(*(k1 - k2)), second.exclude(*(k2 - k1))])
        # the instruction texts (a non-tensor stack) in batch order, as the loss and the actor read them
        batch.set(K.INSTRUCTION, first.get(K.INSTRUCTION).tolist() + second.get(K.INSTRUCTION).tolist())
        return batch

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        return self.sample_shard(0, 1, int(batch_size or self.primary.buffer._batch_size))

