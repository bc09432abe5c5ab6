"""Headless multi-camera rendering straight on MuJoCo's low-level API.

Per camera a single render pass that reads RGB and depth together
(``mjr_readPixels`` returns both), which halves the passes compared with rendering RGB and depth separately.
Segmentation (for the semantic feature teacher) is an optional extra pass. Set ``MUJOCO_GL=egl`` before
importing mujoco (``nsactor.envs`` does this) for Mesa or NVIDIA EGL without a display.
"""

from __future__ import annotations

import atexit
import os
import weakref
from dataclasses import dataclass

import mujoco
import numpy as np

from ..geometry import quat_to_matrix


@dataclass
class CameraFrame:
    rgb: np.ndarray  # uint8 [H, W, 3]
    depth: np.ndarray  # float32 [H, W], metres along the optical axis
    intrinsics: np.ndarray  # float32 [3, 3]
    extrinsics: np.ndarray  # float32 [4, 4], camera-to-world, OpenCV axes
    segmentation: np.ndarray | None = None  # int64 [H, W], geom id (-1 background)


_LIVE_RENDERERS: weakref.WeakSet = weakref.WeakSet()


def _close_live_renderers() -> None:
    # Runs before mujoco.egl's own atexit hook (registered earlier, so it runs later) terminates the display;
    # freeing contexts after that raised EGLError noise at interpreter exit.
    for renderer in list(_LIVE_RENDERERS):
        renderer.close()


def _gl_context(width: int, height: int):
    """A GL context for the backend named by ``MUJOCO_GL`` (EGL when unset).

    ``mujoco.GLContext`` fixes its backend when mujoco is first imported, so a user who imported mujoco (or
    mink) before ``nsactor.envs`` would silently get GLFW, which needs a display; we pick explicitly.
    """
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        GLContext = mujoco.GLContext
    return GLContext(width, height)


def camera_intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Pinhole intrinsics of a MuJoCo camera (square pixels, principal point at the image centre)."""
    f = 0.5 * height / np.tan(np.radians(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def camera_extrinsics(model: mujoco.MjModel, data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """Camera-to-world 4x4 in OpenCV axes (x right, y down, z forward) from MuJoCo's camera frame."""
    mat = np.eye(4, dtype=np.float64)
    mat[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    mat[:3, 3] = data.cam_xpos[cam_id]
    return mat.astype(np.float32)


def depth_to_points(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Back-project a depth image [..., H, W] to world-frame points [..., H, W, 3]."""
    h, w = depth.shape[-2:]
    v, u = np.meshgrid(np.arange(h, dtype=np.float32) + 0.5, np.arange(w, dtype=np.float32) + 0.5, indexing="ij")
    fx, fy, cx, cy = intrinsics[..., 0, 0], intrinsics[..., 1, 1], intrinsics[..., 0, 2], intrinsics[..., 1, 2]
    fx, fy, cx, cy = (np.asarray(a)[..., None, None] for a in (fx, fy, cx, cy))
    x = (u - cx) / fx * depth
    y = (v - cy) / fy * depth
    cam = np.stack([x, y, depth], axis=-1)  # [..., H, W, 3]
    rot = extrinsics[..., :3, :3]
    trans = extrinsics[..., :3, 3]
    return (np.einsum("...ij,...hwj->...hwi", rot, cam) + trans[..., None, None, :]).astype(np.float32)


class MultiCameraRenderer:
    """Renders named MuJoCo cameras of one model into RGB-D (+ optional segmentation) at a fixed size."""

    def __init__(self, model: mujoco.MjModel, height: int = 128, width: int = 128, max_geom: int = 2000):
        if height <= 0 or width <= 0:
            raise ValueError(f"image size must be positive, got height={height}, width={width}")
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image size {height}x{width} exceeds the offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}; raise <visual><global offwidth/offheight>"
            )
        self.model = model
        self.height, self.width = height, width
        self._gl = _gl_context(width, height)
        if not _LIVE_RENDERERS:
            atexit.register(_close_live_renderers)
        _LIVE_RENDERERS.add(self)
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._viewport = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._depth = np.empty((height, width), dtype=np.float32)
        extent = model.stat.extent
        self._near = model.vis.map.znear * extent
        self._far = model.vis.map.zfar * extent

    def camera_id(self, name: str) -> int:
        cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cam_id < 0:
            raise KeyError(f"camera {name!r} is not in the model")
        return cam_id

    def render(self, data: mujoco.MjData, camera_ids: list[int], segmentation: bool = False) -> list[CameraFrame]:
        self._gl.make_current()
        frames = []
        for cam_id in camera_ids:
            # A full scene update per camera: updating only the camera left stale lighting (measured).
            self._camera.fixedcamid = cam_id
            mujoco.mjv_updateScene(self.model, data, self._option, self._perturb, self._camera,
                                   mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            mujoco.mjr_render(self._viewport, self._scene, self._con)
            mujoco.mjr_readPixels(self._rgb, self._depth, self._viewport, self._con)
            # OpenGL's buffer is bottom-up; depth is non-linear in [0, 1] between near and far.
            rgb = np.flipud(self._rgb).copy()
            z = np.flipud(self._depth)
            depth = (self._near / (1.0 - z * (1.0 - self._near / self._far))).astype(np.float32)
            seg = self._render_segmentation() if segmentation else None
            fovy = float(self.model.cam_fovy[cam_id])
            frames.append(
                CameraFrame(
                    rgb=rgb,
                    depth=depth,
                    intrinsics=camera_intrinsics(fovy, self.height, self.width),
                    extrinsics=camera_extrinsics(self.model, data, cam_id),
                    segmentation=seg,
                )
            )
        return frames

    def _render_segmentation(self) -> np.ndarray:
        """Geom id per pixel (-1 for background or non-geom objects) for the camera set in the scene."""
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mujoco.mjr_render(self._viewport, self._scene, self._con)
            mujoco.mjr_readPixels(self._rgb, None, self._viewport, self._con)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = False
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
        img = np.flipud(self._rgb).astype(np.int64)
        segid = img[..., 0] + (img[..., 1] << 8) + (img[..., 2] << 16)  # 0 = background, else scene geom segid + 1
        ngeom = self._scene.ngeom
        lut = np.full(ngeom + 1, -1, dtype=np.int64)
        for i in range(ngeom):
            g = self._scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.segid >= 0:
                lut[g.segid + 1] = g.objid
        segid = np.clip(segid, 0, ngeom)
        return lut[segid]

    def close(self) -> None:
        if getattr(self, "_con", None) is not None:
            self._con.free()
            self._con = None
        if getattr(self, "_gl", None) is not None:
            self._gl.free()
            self._gl = None

    def __del__(self):  # pragma: no cover - best effort GPU/GL resource release
        try:
            self.close()
        except Exception:
            pass


def pose_to_matrix(pos, quat_wxyz) -> np.ndarray:
    mat = np.eye(4)
    mat[:3, :3] = quat_to_matrix(quat_wxyz)
    mat[:3, 3] = pos
    return mat
