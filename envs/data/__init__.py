"""The data path: demonstration storage, loading and sampling, and the rollout engine with its uses.

- ``storage.py``: the on-disk dataset (one memory-mapped file per field, atomic commits, checksums): ``DemoWriter``,
  ``read_metadata``, ``DatasetError``;
- ``sampling.py``: ``load_demos`` (a TorchRL ``TensorDictReplayBuffer`` with task-uniform sampling and PerAct's SE(3)
  augmentation);
- ``rollout.py``: the one rollout engine (seeded jobs, local worker processes or Ray actors in ``ray_pool.py``, one
  driver with the crash rules);
- its uses: ``collection.py`` (``collect_demos``: the expert acts, rows are kept, optionally with DART noise from
  ``perturbation.py``), ``labelled_rollouts.py`` (``collect_labelled_rollouts``: the policy acts, the expert labels
  the states still on its plan, rows are kept) and
  ``evaluation.py`` (``evaluate_policy``: the policy acts, outcomes are kept); ``plan.py``: where a state stands on
  the expert's plan;
- ``keyframes.py``: PerAct's keyframe discovery on recorded trajectories; ``io.py``: atomic file writes.

Nothing here is imported by the simulator (``nsactor.envs.sim``).
"""

from .collection import CollectionConfig, collect_demos
from .evaluation import EvalConfig, evaluate_policy
from .labelled_rollouts import collect_labelled_rollouts
from .perturbation import PerturbConfig
from .sampling import SE3AugmentationConfig, load_demos
from .storage import DatasetError, read_metadata

__all__ = ["CollectionConfig", "DatasetError", "EvalConfig", "PerturbConfig", "SE3AugmentationConfig", "collect_demos",
           "collect_labelled_rollouts", "evaluate_policy", "load_demos", "read_metadata"]
