"""A test policy shared by the evaluation tests (imported by name: ``pythonpath`` in pyproject.toml puts this folder
on ``sys.path``)."""

import torch
from nsactor.envs import keys as K
from tensordict.nn import TensorDictModuleBase


class FixedPose(TensorDictModuleBase):
    """Always the same reachable keyframe, gripper open: never solves a task alone; with the expert's position
    (``OracleMixPolicy``) some episodes succeed and some do not."""

    in_keys = [K.PROPRIO]
    out_keys = [(K.ACTION, f) for f in K.ACTION_FIELDS]

    def forward(self, td):
        td.set((K.ACTION, K.POSITION), torch.tensor([0.3, 0.0, 1.2]))
        td.set((K.ACTION, K.QUATERNION), torch.tensor([0.0, 1.0, 0.0, 0.0]))
        td.set((K.ACTION, K.GRIPPER_OPEN), torch.ones(1, dtype=torch.int64))
        td.set((K.ACTION, K.IGNORE_COLLISIONS), torch.zeros(1, dtype=torch.int64))
        return td
