"""Data-parallel training: torchrun's process group (gloo on CPU, nccl on CUDA), where this process sits in it, and
the loss under ``DistributedDataParallel`` (``train.distributed=true``)."""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass, field

import torch
import torch.distributed as dist
from tensordict import TensorDict, TensorDictBase

from .nsactor import NSactorLoss

TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
# Rank 0 alone evaluates (minutes to hours on CPU) while the other ranks wait in the next collective; the default
# 30 min timeout of a process group would kill a long evaluation.
DIST_TIMEOUT = datetime.timedelta(hours=6)


@dataclass
class DistributedContext:
    """Where this process sits in a data-parallel run (``world_size == 1``: an ordinary one-process run)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def enabled(self) -> bool:
        return dist.is_available() and dist.is_initialized()

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def mean(self, losses: TensorDictBase) -> TensorDictBase:
        """The average over ranks of per-rank scalars (each rank's mean over its equal share = the global mean)."""
        if not self.enabled:
            return losses
        keys = list(losses.keys())
        flat = torch.stack([losses.get(k).detach().float().reshape(()) for k in keys]).to(self.device)
        dist.all_reduce(flat)
        flat /= self.world_size
        return TensorDict({k: v.cpu() for k, v in zip(keys, flat.unbind(0), strict=True)}, batch_size=[])

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is true on any rank (e.g. a wall-clock budget that rank 0 sees run out)."""
        if not self.enabled:
            return bool(flag)
        t = torch.tensor([float(flag)], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def close(self) -> None:
        if self.enabled:
            dist.destroy_process_group()


def init_distributed(enabled: bool, device: str = "cpu") -> DistributedContext:
    """Join the torchrun process group (gloo on CPU, nccl on CUDA) when ``enabled``; refuses to run without one."""
    dev = torch.device(device)
    if not enabled:
        return DistributedContext(device=dev)
    missing = [v for v in TORCHRUN_VARS if v not in os.environ]
    if missing:
        raise RuntimeError(f"train.distributed=true needs the environment torchrun sets up (missing {missing}); "
                           f"launch with: torchrun --nproc_per_node=2 recipes/bc_multitask.py train.distributed=true "
                           f"[overrides]  (several machines: add --nnodes=N --node_rank=I "
                           f"--rdzv_endpoint=HOST:PORT)")
    local_rank = int(os.environ["LOCAL_RANK"])
    if dev.type == "cuda":
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", timeout=DIST_TIMEOUT)
    return DistributedContext(dist.get_rank(), dist.get_world_size(), local_rank, dev)


class _PlainOutputs(torch.nn.Module):
    """The loss with a plain ``dict`` of tensors as output: DDP looks for the output tensors to find the parameters
    a step did not use, and does not look inside a TensorDict."""

    def __init__(self, loss: NSactorLoss):
        super().__init__()
        self.loss = loss

    def forward(self, batch):
        return dict(self.loss(batch).items())


class DataParallelLoss(torch.nn.Module):
    """``DistributedDataParallel`` around an ``NSactorLoss``: the same TensorDict in, named losses out; gradients are
    averaged over the ranks during ``backward``."""

    def __init__(self, loss: NSactorLoss, ctx: DistributedContext):
        super().__init__()
        from torch.nn.parallel import DistributedDataParallel

        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        # the rendering branch (lambda_recon = 0 in the cpu preset) takes no part in the graph
        self.ddp = DistributedDataParallel(_PlainOutputs(loss), device_ids=ids, find_unused_parameters=True)

    def forward(self, batch) -> TensorDictBase:
        return TensorDict(self.ddp(batch), batch_size=[])


def data_parallel(loss: NSactorLoss, ctx: DistributedContext):
    """``loss`` wrapped for data-parallel training in a distributed run (parameters broadcast from rank 0 when
    wrapped), else ``loss`` itself."""
    return DataParallelLoss(loss, ctx) if ctx.enabled else loss


