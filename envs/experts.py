"""The scripted expert as a TorchRL policy: it copies the privileged next expert keyframe into the action.

Because it is a ``TensorDictModuleBase`` reading env keys, it runs inside ``ParallelEnv`` rollouts and TorchRL
collectors like any learned policy (demo collection uses exactly that).
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from . import keys as K


class ExpertPolicy(TensorDictModuleBase):
    """``(expert, field) -> (action, field)`` for every action field."""

    def __init__(self):
        super().__init__()
        self.in_keys = [(K.EXPERT, f) for f in K.ACTION_FIELDS]
        self.out_keys = [(K.ACTION, f) for f in K.ACTION_FIELDS]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for field in K.ACTION_FIELDS:
            tensordict.set((K.ACTION, field), tensordict.get((K.EXPERT, field)).clone())
        return tensordict
