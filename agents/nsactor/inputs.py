"""Observation -> the model's inputs: the policy cameras' world point cloud and colours, the instruction's sentence
embedding and the gripper's current rotation bins (:class:`PrepareInputs`, the actor's first stage)."""

from __future__ import annotations

import torch
from nsactor.envs import keys as K
from nsactor.envs.geometry import quat_to_discrete_euler
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys as A
from .config import NSactorConfig


def depth_to_world_points(depth_BHW: torch.Tensor, K_B33: torch.Tensor, E_B44: torch.Tensor) -> torch.Tensor:
    """Back-project depth (pixel centres, OpenCV camera) to world points ``[B, H*W, 3]``."""
    B, H, W = depth_BHW.shape
    dev = depth_BHW.device
    v, u = torch.meshgrid(torch.arange(H, device=dev) + 0.5, torch.arange(W, device=dev) + 0.5, indexing="ij")
    d = depth_BHW.float()
    fx, fy = K_B33[:, 0, 0, None, None], K_B33[:, 1, 1, None, None]
    cx, cy = K_B33[:, 0, 2, None, None], K_B33[:, 1, 2, None, None]
    cam = torch.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], dim=-1).reshape(B, -1, 3)
    return cam @ E_B44[:, :3, :3].transpose(1, 2) + E_B44[:, None, :3, 3]


def _texts(value) -> list[str]:
    if isinstance(value, str):
        return [value]
    if isinstance(value, (NonTensorData, NonTensorStack)):
        value = value.tolist()
    return [value] if isinstance(value, str) else [str(v) for v in value]


class PrepareInputs(TensorDictModuleBase):
    """Observation -> ``point_cloud``, ``point_colors`` and ``lang_embedding``.

    The language embedding is taken from the input when present (e.g. precomputed per dataset instruction),
    otherwise computed from the ``instruction`` text with the language encoder (cached per string). A missing camera
    field, or neither an instruction nor an embedding, raises a ``KeyError`` naming the key.
    """

    def __init__(self, cfg: NSactorConfig, language_encoder=None):
        super().__init__()
        self.cfg = cfg
        self.language_encoder = language_encoder
        self.camera_keys = [(K.CAMERAS, c, f) for c in cfg.cameras for f in (K.RGB, K.DEPTH, K.INTRINSICS,
                                                                             K.EXTRINSICS)]
        self.current_rotation = cfg.heads.current_rotation
        self.in_keys = self.camera_keys + [K.PROPRIO] + ([K.EE_POSE] if self.current_rotation else [])
        self.out_keys = [A.POINT_CLOUD, A.POINT_COLORS, A.LANG_EMBEDDING] + (
            [A.CURRENT_ROT_BINS] if self.current_rotation else [])

    def point_cloud(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """World points ``[B, N, 3]`` and colours in [0, 1] ``[B, N, 3]`` of the policy cameras."""
        missing = [k for k in self.camera_keys if k not in td.keys(include_nested=True)]
        if missing:
            raise KeyError(f"NSactor needs the policy camera fields {missing} (cameras {list(self.cfg.cameras)}); "
                           f"the input has {sorted(map(str, td.keys(include_nested=True, leaves_only=True)))[:20]}")
        pts, cols = [], []
        for c in self.cfg.cameras:
            cam = td[K.CAMERAS, c]
            pts.append(depth_to_world_points(cam[K.DEPTH], cam[K.INTRINSICS].float(), cam[K.EXTRINSICS].float()))
            cols.append(cam[K.RGB].reshape(cam[K.RGB].shape[0], -1, 3).float() / 255.0)
        return torch.cat(pts, 1), torch.cat(cols, 1)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        pts, cols = self.point_cloud(td)
        td.set(A.POINT_CLOUD, pts)
        td.set(A.POINT_COLORS, cols)
        if A.LANG_EMBEDDING not in td.keys():
            if K.INSTRUCTION not in td.keys():
                raise KeyError(f"NSactor needs the instruction text ({K.INSTRUCTION!r}) or its embedding "
                               f"({A.LANG_EMBEDDING!r}) in the input; neither is present (demo batches from "
                               f"load_demos carry {K.INSTRUCTION!r})")
            if self.language_encoder is None:
                raise ValueError(f"no {A.LANG_EMBEDDING!r} in the input and no language encoder to compute it")
            emb = self.language_encoder.encode(_texts(td.get(K.INSTRUCTION))).float()
            td.set(A.LANG_EMBEDDING, emb.to(pts.device))
        if K.PROPRIO not in td.keys():
            raise KeyError(f"NSactor needs {K.PROPRIO!r} (PerAct's low-dim state) in the input")
        if self.current_rotation:
            if K.EE_POSE not in td.keys():
                raise KeyError(f"NSactor (heads.current_rotation) needs the gripper pose {K.EE_POSE!r} in the input")
            td.set(A.CURRENT_ROT_BINS, _rotation_bins(td.get(K.EE_POSE)[:, 3:]).to(pts.device))
        return td


@torch.compiler.disable  # numpy on the host: torch.compile traces numpy as tensors, so it runs eager here
def _rotation_bins(quat_B4: torch.Tensor) -> torch.Tensor:
    """The discrete Euler bins of the gripper's quaternions (``envs.geometry.quat_to_discrete_euler``)."""
    return torch.from_numpy(quat_to_discrete_euler(quat_B4.detach().cpu().double().numpy()))
