"""phone_on_base (RLBench): pick up a landline handset and put it on its base.

Sizes and poses from ``rlbench-tasks.md`` §7 (task-base 'rel' coordinates): the handset (0.269 x 0.060 x 0.066,
0.271 kg) lies along x at rel (0.002, 0.237); the base (0.282 x 0.203 x 0.050) is centred at the origin with its
slot at y = 0.066, where the success volume (0.15 x 0.05 x 0.05, z 0.039-0.089) sits. Success needs the handset
in the slot volume and nothing grasped. Our handset is two end pieces joined by a raised handle, which the expert
grasps from above across its width.
"""

from __future__ import annotations

import numpy as np

from ..props import add_sensor, attach_free, attach_static, compound
from ..skills import grasp_sequence, place_sequence
from ..task import Keyframe, Task

HANDSET_REL = (0.002, 0.237)
SLOT_Y = 0.066
_BLACK = (0.12, 0.12, 0.13)
_GREY = (0.55, 0.56, 0.58)


def handset():
    parts = [
        dict(type="box", size=(0.03, 0.03, 0.0225), pos=(-0.1045, 0, 0.0225), rgba=_BLACK, mass=0.09),
        dict(type="box", size=(0.03, 0.03, 0.0225), pos=(0.1045, 0, 0.0225), rgba=_BLACK, mass=0.09),
        dict(type="box", size=(0.0795, 0.0175, 0.0125), pos=(0, 0, 0.045), rgba=_BLACK, mass=0.091),
    ]
    return compound("phone", parts, semantic="phone")


def phone_base():
    parts = [
        dict(type="box", size=(0.141, 0.1015, 0.01), pos=(0, 0, 0.01), rgba=_GREY),
        dict(type="box", size=(0.141, 0.01, 0.015), pos=(0, SLOT_Y - 0.045, 0.035), rgba=_GREY),
        dict(type="box", size=(0.141, 0.01, 0.015), pos=(0, SLOT_Y + 0.045, 0.035), rgba=_GREY),
        dict(type="box", size=(0.05, 0.04, 0.02), pos=(0, -0.05, 0.04), rgba=(0.3, 0.3, 0.32)),  # keypad block
    ]
    return compound("phone_base", parts, semantic="phone base")


class PhoneOnBase(Task):
    name = "phone_on_base"
    num_variations = 1
    templates = (
        "put the phone on the base",
        "put the phone on the stand",
        "put the hone on the hub",  # sic, as in RLBench
        "grasp the phone and put it on the base",
        "place the phone on the base",
        "put the phone back on the base",
    )
    base_yaw_range = (-np.pi, np.pi)
    graspables = ("phone",)

    def build(self, arena, base) -> None:
        attach_free(arena, handset(), pos=(0, 0, -1))
        attach_static(base, phone_base())
        add_sensor(base, "success", pos=(0.001, SLOT_Y, 0.064), half_size=(0.075, 0.025, 0.025))

    def static_obstacles(self) -> tuple[str, ...]:
        return ("phone_base/",)

    def init_episode(self, sim, variation, rng) -> None:
        pos, quat = self.to_world(sim, (*HANDSET_REL, 0.0005))
        sim.set_free_pose("phone/", pos, quat)

    def success(self, sim) -> bool:
        return sim.overlaps("phone/", "success") and sim.nothing_grasped("phone/")

    def expert_keyframes(self, sim) -> list[Keyframe]:
        # RLBench wp0-wp4: above the handset, grasp (close), lift (ignore_collisions), above the slot, lower and
        # release (ignore_collisions); pointing down with the fingers across the handset.
        rpy = (180.0, -3.0, 180.0)
        return (grasp_sequence(self, sim, (0.029, 0.240, 0.050), rpy, approach=0.075, lift=0.075)
                + place_sequence(self, sim, (0.028, SLOT_Y, 0.111), rpy, approach=0.047))


TASKS = (PhoneOnBase,)
