"""Composable MJCF props shared by the tasks (each is its own ``mjcf.RootElement`` to attach).

Props are built from primitives so they render fast in software and collide predictably. Dynamic props are
attached as free bodies (``attach_free``); static and articulated props are attached under the task base body.
Sensor volumes are invisible sites in the task-base frame; :mod:`nsactor.envs.sim` tests overlap against them with
RLBench's "any part of the object inside the volume" semantics.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from dm_control import mjcf

Color = Sequence[float]


def _rgba(color: Color) -> tuple[float, float, float, float]:
    c = tuple(float(x) for x in color)
    return c if len(c) == 4 else (*c, 1.0)


def box(name: str, half_size: Sequence[float], rgba: Color = (0.8, 0.2, 0.2), mass: float | None = 0.1,
        friction: Sequence[float] = (1.0, 0.005, 0.0001), semantic: str | None = None) -> mjcf.RootElement:
    """A single box body (use as a free object with ``attach_free`` or as a static part)."""
    root = mjcf.RootElement(model=name)
    kw = {"mass": mass} if mass is not None else {}
    root.worldbody.add("geom", name=semantic or name, type="box", size=half_size, rgba=_rgba(rgba),
                       friction=friction, condim=4, **kw)
    return root


def cylinder(name: str, radius: float, half_height: float, rgba: Color = (0.2, 0.5, 0.8), mass: float | None = 0.1,
             semantic: str | None = None) -> mjcf.RootElement:
    root = mjcf.RootElement(model=name)
    kw = {"mass": mass} if mass is not None else {}
    root.worldbody.add("geom", name=semantic or name, type="cylinder", size=(radius, half_height),
                       rgba=_rgba(rgba), condim=4, **kw)
    return root


def add_parts(body, parts: Sequence[dict], label: str) -> None:
    """Add primitive geoms (dicts of geom attributes) to an MJCF body; names default to ``<label>_<i>``."""
    for i, part in enumerate(parts):
        attrs = dict(part)
        attrs.setdefault("name", f"{label}_{i}")
        attrs.setdefault("condim", 4)
        if "rgba" in attrs:
            attrs["rgba"] = _rgba(attrs["rgba"])
        body.add("geom", **attrs)


def compound(name: str, parts: Sequence[dict], semantic: str | None = None) -> mjcf.RootElement:
    """A rigid body made of several primitive geoms; each part is a dict of geom attributes.

    Geom names default to ``<semantic or name>_<i>`` so every part maps to the same semantic label.
    """
    root = mjcf.RootElement(model=name)
    add_parts(root.worldbody, parts, semantic or name)
    return root


def flat_target(name: str, half_size_xy: Sequence[float], rgba: Color, thickness: float = 0.0005,
                semantic: str | None = None) -> mjcf.RootElement:
    """A coloured square painted on the table (visual only, no collision), like RLBench's target planes."""
    root = mjcf.RootElement(model=name)
    root.worldbody.add("geom", name=semantic or name, type="box", size=(*half_size_xy, thickness),
                       pos=(0, 0, thickness), rgba=_rgba(rgba), contype=0, conaffinity=0, group=1, mass=0)
    return root


def attach_free(parent: mjcf.RootElement, prop: mjcf.RootElement, pos=(0.0, 0.0, 0.0)):
    """Attach ``prop`` to the worldbody of ``parent`` with a free joint (a dynamic object)."""
    frame = parent.worldbody.attach(prop)
    frame.pos = pos
    frame.add("freejoint", name=f"{prop.model}_free")
    return frame


def attach_static(body, prop: mjcf.RootElement, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0)):
    """Attach ``prop`` rigidly under ``body`` (a static part of the task base) through a mounting site."""
    site = body.add("site", name=f"{prop.model}_mount", pos=pos, quat=quat, size=(0.001,), group=5, rgba=(0, 0, 0, 0))
    return site.attach(prop)


def add_sensor(body, name: str, pos: Sequence[float], half_size: Sequence[float],
               quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0)):
    """An invisible box sensor volume (RLBench proximity sensor) under ``body`` in its local frame."""
    return body.add("site", name=name, type="box", pos=pos, quat=quat, size=half_size, rgba=(0, 1, 0, 0.15),
                    group=5)


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])
