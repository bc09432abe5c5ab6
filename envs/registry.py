"""Task registry: ``make_env(name, **kw)`` and the list of registered names.

Training tasks are the paper's ten (Table I); evaluation-only tasks are the generalization variants
(Table III), never used for training. ``ALL_TASKS`` fixes the order that defines ``task_id``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from .sim.task import Task

_REGISTRY: dict[str, Callable[[], Task]] = {}


def register_task(cls: type[Task]) -> type[Task]:
    if cls.name in _REGISTRY:
        raise ValueError(f"task {cls.name!r} is registered twice")
    _REGISTRY[cls.name] = cls
    return cls


def _load() -> None:
    if _REGISTRY:
        return
    from .sim.tasks import load_task_classes

    for cls in load_task_classes():
        register_task(cls)


def registered_tasks(include_eval_only: bool = True) -> list[str]:
    """Registered task names in registry order (training tasks first)."""
    _load()
    names = [n for n, c in _REGISTRY.items() if not c.eval_only]
    if include_eval_only:
        names += [n for n, c in _REGISTRY.items() if c.eval_only]
    return names


def training_tasks() -> list[str]:
    return registered_tasks(include_eval_only=False)


def eval_only_tasks() -> list[str]:
    _load()
    return [n for n, c in _REGISTRY.items() if c.eval_only]


def get_task_class(name: str) -> type[Task]:
    _load()
    if name not in _REGISTRY:
        raise KeyError(f"unknown task {name!r}; registered tasks: {registered_tasks()}")
    return _REGISTRY[name]


def task_id(name: str) -> int:
    return registered_tasks().index(get_task_class(name).name)


def resolve_tasks(spec: str | Iterable[str]) -> list[str]:
    """``'all'`` (every registered task), ``'train'`` (training tasks), ``'eval_only'``, one name, or a list."""
    if isinstance(spec, str):
        if spec == "all":
            return registered_tasks()
        if spec == "train":
            return training_tasks()
        if spec == "eval_only":
            return eval_only_tasks()
        spec = [s.strip() for s in spec.strip("[]").split(",") if s.strip()]
    names = [str(s) for s in spec]
    for n in names:
        get_task_class(n)
    return names


def make_env(task_name: str, **kwargs):
    """Build the TorchRL env of a registered task (kwargs go to :class:`PandaKeyframeEnv`)."""
    from .env import PandaKeyframeEnv

    cls = get_task_class(task_name)
    return PandaKeyframeEnv(cls(), task_id=task_id(task_name), **kwargs)
