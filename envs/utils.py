"""Small I/O helpers: atomic file writes (a killed process never leaves a half-written file)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync it, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | os.PathLike, obj, indent: int = 2) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=indent) + "\n").encode())


ENGINES = ("local", "ray")


def check_engine(engine: str) -> str:
    """``engine`` of collection and evaluation: local worker processes or Ray actors."""
    if engine not in ENGINES:
        raise ValueError(f"engine={engine!r} is not supported; use one of {', '.join(ENGINES)} "
                         f"(ray needs the optional extra: pip install -e '.[ray]')")
    return engine


def limit_worker_threads(threads: int = 1) -> None:
    """Give one env worker process ``threads`` cores' worth of threads: torch's intra-op pool and Mesa llvmpipe's
    render threads (``LP_NUM_THREADS``; by default llvmpipe starts one per core in every worker, so W workers
    oversubscribe the machine: measured on 2 cores, 2 collection workers went from 90-109 to 110 demos/min).
    Call it in the worker before its first GL context; an ``LP_NUM_THREADS`` set by the user is kept."""
    import torch

    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    torch.set_num_threads(threads)
