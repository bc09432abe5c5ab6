"""Golden outputs of the NSactor actor and loss: weights made from their state-dict names, a synthetic batch, and the
outputs the code gives on them.

The weights of every entry are drawn from a generator seeded by the entry's *name* (CRC32), so a manifest of names
and shapes (a few KB) stands for a whole checkpoint: the test rebuilds the checkpoint of the layout the manifest was
recorded with, loads it through the same path a user's old checkpoint takes (``load_policy``, the model-schema
migration included) and compares actions, Q-values and losses with the recorded ones.

Regenerate after a change that is *meant* to alter the outputs (the artifact then records the new layout):
``python tests/agents/artifacts/make_golden.py``.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import torch
from tensordict import TensorDict

# configurations recorded: the shipping preset, its ablation and a single-level variant that takes the other paths
# (no fine level, the KV-cached transformer at inference, hard tokens, the whitened instruction, the local-mean decode)
GOLDEN_CONFIGS = {
    "cpu": {},
    "cpu_none": {"predictor": "none"},
    "cpu_single_level": {"fine": {"grid_size": 0}, "kv_cache": True, "token_mode": "hard", "lang_norm": "whiten",
                         "translation_decode": "local_mean"},
}
BATCH = 3
IMAGE_SIZE = 48


def name_seed(name: str) -> int:
    return zlib.crc32(name.encode())


def fill(name: str, shape, dtype) -> torch.Tensor:
    """A deterministic tensor for state-dict entry ``name``: weights at a fan-in scale, norm scales near 1, biases
    and buffers small; integer entries are a fixed count."""
    shape = tuple(shape)
    if not dtype.is_floating_point:
        return torch.full(shape, 7, dtype=dtype)
    g = torch.Generator().manual_seed(name_seed(name))
    x = torch.randn(shape, generator=g, dtype=torch.float64)
    if len(shape) >= 2:
        fan_in = math.prod(shape[1:])
        x = x / math.sqrt(fan_in)
    elif name.endswith("weight"):
        x = 1.0 + 0.1 * x
    else:
        x = 0.1 * x
    return x.to(dtype)


def filled_state(manifest_entries: list) -> dict:
    return {name: fill(name, shape, getattr(torch, dtype)) for name, shape, dtype in manifest_entries}


def manifest_entries(state: dict) -> list:
    return [[k, list(v.shape), str(v.dtype).removeprefix("torch.")] for k, v in state.items()]


def _look_at(eye, target) -> np.ndarray:
    """Camera-to-world 4x4 (OpenCV axes: x right, y down, z forward)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    E = np.eye(4)
    E[:3, 0], E[:3, 1], E[:3, 2], E[:3, 3] = x, y, z, eye
    return E


def synthetic_batch(batch: int = BATCH, image_size: int = IMAGE_SIZE, seed: int = 0) -> TensorDict:
    """A demo-like batch: the front camera over a table plane with random heights on it, random colours, proprio,
    gripper pose, a unit sentence embedding and action labels inside the scene bounds."""
    g = torch.Generator().manual_seed(seed)
    H = W = image_size
    f = 0.5 * W / math.tan(math.radians(25.0))
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float32)
    E = torch.from_numpy(_look_at((1.5, 0.0, 1.8), (0.2, 0.0, 0.95))).float()
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    ray_cam = torch.stack([(u - W / 2) / f, (v - H / 2) / f, torch.ones_like(u)], -1)  # depth-1 rays
    ray_world_z = ray_cam @ E[:3, :3].T[:, 2]
    plane = (0.752 - E[2, 3]) / ray_world_z  # depth at which each ray meets the table plane
    depth = plane[None] * (1.0 - 0.25 * torch.rand(batch, H, W, generator=g))
    rgb = torch.randint(0, 256, (batch, H, W, 3), generator=g, dtype=torch.uint8)
    lang = torch.randn(batch, 384, generator=g)
    lang = lang / lang.norm(dim=-1, keepdim=True)
    quat = torch.randn(batch, 4, generator=g)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    pos = torch.tensor([0.2, 0.0, 0.85]) + (torch.rand(batch, 3, generator=g) - 0.5) * torch.tensor([0.6, 0.6, 0.3])
    label_quat = torch.randn(batch, 4, generator=g)
    label_quat = label_quat / label_quat.norm(dim=-1, keepdim=True)
    cam = TensorDict({"rgb": rgb, "depth": depth.float(), "intrinsics": K.expand(batch, 3, 3).clone(),
                      "extrinsics": E.expand(batch, 4, 4).clone()}, batch_size=[batch])
    proprio = torch.cat([torch.randint(0, 2, (batch, 1), generator=g).float(), torch.rand(batch, 2, generator=g) * 0.04,
                         torch.rand(batch, 1, generator=g) * 2 - 1], -1)
    ee = torch.cat([pos + 0.05, quat], -1)
    action = TensorDict({
        "position": pos, "quaternion": label_quat,
        "rot_bins": torch.randint(0, 72, (batch, 3), generator=g),
        "gripper_open": torch.randint(0, 2, (batch, 1), generator=g),
        "ignore_collisions": torch.randint(0, 2, (batch, 1), generator=g),
    }, batch_size=[batch])
    return TensorDict({"cameras": TensorDict({"front": cam}, batch_size=[batch]), "proprio": proprio,
                       "ee_pose": ee, "lang_embedding": lang, "action": action}, batch_size=[batch])


# what is compared: the greedy action and every Q-value the policy returns, and the loss's named values
ACTION_KEYS = [("action", "position"), ("action", "quaternion"), ("action", "gripper_open"),
               ("action", "ignore_collisions")]
Q_KEYS = ["q_trans", "q_trans_fine", "fine_box", "q_rot", "q_open", "q_collide"]
