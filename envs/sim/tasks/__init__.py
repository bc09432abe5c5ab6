"""Registered tasks, in registry order (this order defines ``task_id``).

Each module exposes ``TASKS``, a tuple of Task classes. Training tasks come first (the paper's Table I order is
free; ours is fixed here), then the evaluation-only generalization variants of Table III.
"""

from __future__ import annotations

import importlib

TASK_MODULES = (
    "slide_block_to_color_target",
    "phone_on_base",
    "turn_tap",
    "reach_and_drag",
    "open_fridge",
    "put_item_in_drawer",
    "sweep_to_dustpan_of_size",
    "meat_off_grill",
    "place_wine_at_rack_location",
    "put_money_in_safe",
)


def load_task_classes() -> list:
    classes = []
    for name in TASK_MODULES:
        classes.extend(importlib.import_module(f"{__name__}.{name}").TASKS)
    return classes
