"""DART noise on the expert's keyframes during demo collection: the perturbation config and its draws.

:class:`PerturbConfig` is ``CollectionConfig.perturb``; :func:`~nsactor.envs.data.collection.record_demo` asks
it which keyframes to perturb (``probability``) and for a noisy copy of each such pose (:meth:`PerturbConfig.apply`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import SCENE_BOUNDS, quat_multiply

__all__ = ["PerturbConfig"]


@dataclass(frozen=True)
class PerturbConfig:
    """DART (Laskey et al. 2017): the expert executes noisy versions of its keyframes, and every row keeps the clean
    keyframe of the plan as its label, so the data show the states just off the plan and the way back to it.

    Only *perturbable* keyframes get noise (``plan.perturbable``: approach poses, retreats, transports of a grasped
    object): noise on a grasp, a release or a push would change the world in a way the plan cannot recover from.
    The position gets Gaussian noise of ``translation_m`` per axis and the orientation a rotation about a random axis
    by a Gaussian angle of ``rotation_deg``, both clipped at two standard deviations; a noisy position outside the
    scene bounds is drawn again. A perturbed demo is kept only if the episode still succeeds (else the next seed is
    tried, as for any failed demo).
    """

    translation_m: float = 0.0  # standard deviation per axis, metres (0: off)
    rotation_deg: float = 0.0  # standard deviation of the rotation angle, degrees (0: off)
    probability: float = 1.0  # chance that an eligible (free-space) keyframe is perturbed

    MAX_TRANSLATION_M = 0.1  # 2 sigma = 20 cm: beyond that the noise leaves the 1 m workspace around the task
    MAX_ROTATION_DEG = 45.0

    def __post_init__(self):
        if not 0.0 <= self.translation_m <= self.MAX_TRANSLATION_M:
            raise ValueError(f"perturb.translation_m={self.translation_m!r}: expected a standard deviation in "
                             f"[0, {self.MAX_TRANSLATION_M}] m (larger noise leaves the workspace "
                             f"{list(SCENE_BOUNDS)})")
        if not 0.0 <= self.rotation_deg <= self.MAX_ROTATION_DEG:
            raise ValueError(f"perturb.rotation_deg={self.rotation_deg!r}: expected a standard deviation in "
                             f"[0, {self.MAX_ROTATION_DEG}] degrees")
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"perturb.probability={self.probability!r}: expected a value in [0, 1]")

    @property
    def active(self) -> bool:
        return self.probability > 0 and (self.translation_m > 0 or self.rotation_deg > 0)

    def apply(self, position: np.ndarray, quaternion: np.ndarray, rng: np.random.Generator):
        """A noisy copy of one keyframe pose (position inside the scene bounds)."""
        pos = np.asarray(position, dtype=np.float64)
        noisy = pos
        if self.translation_m > 0:
            lo, hi = np.asarray(SCENE_BOUNDS[:3]), np.asarray(SCENE_BOUNDS[3:])
            for _ in range(20):
                cand = pos + np.clip(rng.normal(0.0, self.translation_m, 3), -2 * self.translation_m,
                                     2 * self.translation_m)
                if np.all(cand >= lo) and np.all(cand <= hi):
                    noisy = cand
                    break
        quat = np.asarray(quaternion, dtype=np.float64)
        if self.rotation_deg > 0:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis) + 1e-12
            angle = np.radians(np.clip(rng.normal(0.0, self.rotation_deg), -2 * self.rotation_deg,
                                       2 * self.rotation_deg))
            dq = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
            quat = quat_multiply(dq, quat)
            quat = quat / np.linalg.norm(quat)
        return noisy, quat
