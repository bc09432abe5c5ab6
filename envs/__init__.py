"""NSactor simulation: MuJoCo Franka Panda keyframe tasks as TorchRL environments.

Importing this package sets ``MUJOCO_GL=egl`` (headless rendering) and ``LP_NUM_THREADS=1`` unless the user chose
otherwise, and imports
torch/torchrl before MuJoCo's GL stack: importing torchrl after an EGL context exists segfaults
(google-deepmind/mujoco#644; reproduced with torchrl 0.14).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's llvmpipe renders our 128x128 frames faster on one thread than on two (measured: 2.1 vs 4.8 ms for one
# RGB-D camera), and parallel env workers then do not fight over the cores.
os.environ.setdefault("LP_NUM_THREADS", "1")

import torch  # noqa: E402,F401  (import order matters, see docstring)
import torchrl  # noqa: E402,F401

from .registry import eval_only_tasks, make_env, registered_tasks, resolve_tasks, training_tasks  # noqa: E402

__all__ = ["make_env", "registered_tasks", "training_tasks", "eval_only_tasks", "resolve_tasks"]
