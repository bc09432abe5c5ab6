"""The scripted expert as a TorchRL policy: it copies the privileged next expert keyframe into the action.

Because it is a ``TensorDictModuleBase`` reading env keys, it runs inside ``ParallelEnv`` rollouts and TorchRL
collectors like any learned policy (demo collection uses exactly that).
"""

from __future__ import annotations

import torch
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


class OracleMixPolicy(TensorDictModuleBase):
    """A policy whose chosen action fields are replaced by the expert's (a diagnostic of which head limits success).

    ``OracleMixPolicy(policy, fields=("quaternion",))`` evaluates ``policy`` with the expert's rotation: success
    then measures the other heads alone. Where the expert has no keyframe left (``("expert", "valid")`` false)
    the policy's own action is kept.
    """

    def __init__(self, policy, fields):
        super().__init__()
        bad = [f for f in fields if f not in K.ACTION_FIELDS]
        if bad:
            raise ValueError(f"oracle fields {bad} are not action fields; expected a subset of {K.ACTION_FIELDS}")
        self.policy = policy
        self.fields = tuple(fields)
        self.in_keys = list(dict.fromkeys([*policy.in_keys, *[(K.EXPERT, f) for f in self.fields],
                                           (K.EXPERT, K.EXPERT_VALID)]))
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        valid = tensordict.get((K.EXPERT, K.EXPERT_VALID)).reshape(-1).bool()
        for field in self.fields:
            act = tensordict.get((K.ACTION, field))
            exp = tensordict.get((K.EXPERT, field)).to(act.dtype).reshape(act.shape)
            mask = valid.reshape(valid.shape + (1,) * (act.ndim - valid.ndim))
            tensordict.set((K.ACTION, field), torch.where(mask, exp, act))
        return tensordict


def oracle_mix_factory(policy_factory, fields):
    """Picklable factory for evaluation workers: ``OracleMixPolicy(policy_factory(), fields)``."""
    return OracleMixPolicy(policy_factory(), fields)
