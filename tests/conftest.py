import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import nsactor.envs  # noqa: E402,F401  (imports torch/torchrl before any GL context, see nsactor.envs)
