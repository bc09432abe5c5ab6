"""The table-top arena: floor, table, lights, RLBench's cameras and a ring of neural-field views.

The static cameras sit where RLBench's ``task_design.ttt`` puts them, as PerAct's released data record them
(``rlbench-format.md`` section 3.3: each camera's position, optical axis and 40 deg field of view, near / far planes;
the roll follows from a level image x axis, which matches every recorded rotation); the table top is at 0.750 m
as in those data. The wrist camera is on the hand (``robot.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from dm_control import mjcf

from ..geometry import SCENE_BOUNDS, look_at, matrix_to_quat

TABLE_HEIGHT = 0.750  # RLBench's table top (PerAct's data: world z of the table surface)
# the scene's version: demos rendered under another one (other cameras or table) are not reused (2: RLBench's poses)
SCENE_VERSION = 2
TABLE_HALF_SIZE = (0.75, 0.9, 0.02)
TABLE_CENTER_XY = (0.2, 0.0)
ROBOT_BASE_POS = (-0.27, 0.0, TABLE_HEIGHT)  # RLBench: joint-1 axis at about (-0.268, -0.006) on the table

# Rendering near/far planes are expressed in model.stat.extent units; we fix extent = 1 so they are metres.
Z_NEAR = 0.01
Z_FAR = 10.0


@dataclass(frozen=True)
class CameraSpec:
    """A static camera looking from ``eye`` towards ``target`` (image x level), ``fovy`` degrees, and the near / far
    planes (m) that RLBench records for it (the RLBench exporter packs depth between them)."""

    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy: float = 45.0
    near: float = Z_NEAR
    far: float = Z_FAR


def rlbench_camera(name: str, eye, axis, fovy: float, far: float) -> CameraSpec:
    """RLBench's camera at ``eye`` looking along ``axis`` (its position and optical axis in PerAct's data)."""
    target = tuple(float(e + a) for e, a in zip(eye, axis, strict=True))
    return CameraSpec(name, eye=tuple(float(e) for e in eye), target=target, fovy=fovy, near=0.01, far=far)


POLICY_CAMERAS = ("front", "left_shoulder", "right_shoulder", "wrist")

# RLBench's poses (rlbench-format.md section 3.3): the columns "optical axis" and "near / far" of its table
STATIC_CAMERAS = (
    rlbench_camera("front", eye=(1.35, 0.0, 1.58), axis=(-0.9063, 0.0, -0.4226), fovy=40.0, far=4.5),
    rlbench_camera("left_shoulder", eye=(-0.175, 0.2, 1.98), axis=(0.4162, -0.0734, -0.9063), fovy=40.0, far=3.2),
    rlbench_camera("right_shoulder", eye=(-0.175, -0.2, 1.98), axis=(0.4162, 0.0734, -0.9063), fovy=40.0, far=3.2),
)
# RLBench's fifth camera: stored in its datasets, used by no policy here (only the RLBench exporter renders it)
OVERHEAD_CAMERA = rlbench_camera("overhead", eye=(-0.175, 0.0, 2.43), axis=(0.4226, 0.0, -0.9063), fovy=40.0, far=3.3)
# RLBench's wrist camera planes (its pose is in robot.py)
WRIST_NEAR_FAR = (0.01, 3.5)


def camera_planes(name: str) -> tuple[float, float]:
    """The near / far planes (m) RLBench records for camera ``name`` (the renderer's own for any other camera)."""
    if name == "wrist":
        return WRIST_NEAR_FAR
    spec = {c.name: c for c in STATIC_CAMERAS + (OVERHEAD_CAMERA,)}.get(name)
    return (spec.near, spec.far) if spec is not None else (Z_NEAR, Z_FAR)


def nerf_ring(num_views: int = 19, radius: float = 1.25, center=(0.2, 0.0, 0.8), heights=(0.45, 0.8),
              fovy: float = 50.0) -> tuple[CameraSpec, ...]:
    """Evenly spaced views circling the workspace (GNFactor records circling-camera views), alternating heights."""
    specs = []
    for i in range(num_views):
        azimuth = 2.0 * np.pi * i / max(num_views, 1)
        h = heights[i % len(heights)]
        eye = (center[0] + radius * np.cos(azimuth), center[1] + radius * np.sin(azimuth), center[2] + h)
        specs.append(CameraSpec(f"nerf_{i:02d}", eye=tuple(float(x) for x in eye), target=tuple(center), fovy=fovy))
    return tuple(specs)


def camera_quat_mujoco(eye, target) -> np.ndarray:
    """MuJoCo camera quaternion (camera looks along its -z, y up) for a look-at pose."""
    cam_to_world_cv = look_at(eye, target)[:3, :3]
    # OpenCV axes (x right, y down, z forward) to MuJoCo camera axes (x right, y up, z backward).
    return matrix_to_quat(cam_to_world_cv @ np.diag([1.0, -1.0, -1.0]))


@dataclass
class ArenaConfig:
    nerf_views: int = 19
    extra_cameras: tuple[CameraSpec, ...] = field(default_factory=tuple)


def build_arena(config: ArenaConfig | None = None) -> mjcf.RootElement:
    """Arena MJCF: physics options tuned for contact-rich grasping and fast software rendering."""
    config = config or ArenaConfig()
    root = mjcf.RootElement(model="nsactor_arena")
    root.compiler.angle = "radian"
    # 2 ms step (stable with the Panda's servo gains); elliptic cones + impratio improve grasp friction.
    root.option.timestep = 0.002
    root.option.integrator = "implicitfast"
    root.option.cone = "elliptic"
    root.option.impratio = 10
    # Shadows and multisampling cost ~35 ms per frame in Mesa software rendering (measured); turn them off.
    root.visual.quality.shadowsize = 0
    root.visual.quality.offsamples = 0
    root.visual.map.znear = Z_NEAR
    root.visual.map.zfar = Z_FAR
    root.visual.headlight.ambient = (0.35, 0.35, 0.35)
    root.visual.headlight.diffuse = (0.45, 0.45, 0.45)
    root.visual.headlight.specular = (0.0, 0.0, 0.0)
    root.statistic.extent = 1.0
    root.statistic.center = (0.2, 0.0, 1.0)

    root.asset.add("texture", name="grid", type="2d", builtin="checker", rgb1=(0.32, 0.34, 0.36),
                   rgb2=(0.28, 0.30, 0.32), width=64, height=64)
    root.asset.add("material", name="floor", texture="grid", texrepeat=(8, 8))
    root.worldbody.add("geom", name="floor", type="plane", size=(3, 3, 0.1), material="floor", contype=1,
                       conaffinity=1, group=0)
    root.worldbody.add("light", name="key", pos=(1.0, -0.5, 2.5), dir=(-0.4, 0.2, -1.0), directional=True,
                       castshadow=False, diffuse=(0.5, 0.5, 0.5))
    root.worldbody.add("light", name="fill", pos=(-0.5, 0.8, 2.5), dir=(0.3, -0.3, -1.0), directional=True,
                       castshadow=False, diffuse=(0.25, 0.25, 0.25))

    table = root.worldbody.add("body", name="table", pos=(*TABLE_CENTER_XY, TABLE_HEIGHT - TABLE_HALF_SIZE[2]))
    table.add("geom", name="table_top", type="box", size=TABLE_HALF_SIZE, rgba=(0.72, 0.62, 0.50, 1.0),
              friction=(0.5, 0.005, 0.0001), group=0)
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg_pos = (sx * (TABLE_HALF_SIZE[0] - 0.05), sy * (TABLE_HALF_SIZE[1] - 0.05), -(TABLE_HEIGHT - 0.04) / 2)
            table.add("geom", name=f"table_leg_{'p' if sx > 0 else 'n'}{'p' if sy > 0 else 'n'}", type="box",
                      pos=leg_pos, size=(0.03, 0.03, (TABLE_HEIGHT - 0.04) / 2), rgba=(0.45, 0.38, 0.30, 1.0),
                      contype=0, conaffinity=0, group=0)

    for spec in STATIC_CAMERAS + (OVERHEAD_CAMERA,) + nerf_ring(config.nerf_views) + tuple(config.extra_cameras):
        root.worldbody.add("camera", name=spec.name, pos=spec.eye, quat=camera_quat_mujoco(spec.eye, spec.target),
                           fovy=spec.fovy)
    # The PerAct scene bounds, visible only in debug renders (group 5 is hidden by default).
    b = np.asarray(SCENE_BOUNDS)
    root.worldbody.add("site", name="scene_bounds", type="box", pos=(b[:3] + b[3:]) / 2, size=(b[3:] - b[:3]) / 2,
                       rgba=(0, 0, 1, 0.05), group=5)
    return root


def outside_view(model, data, camera: str, points_N3: np.ndarray, image_size: int = 128) -> np.ndarray:
    """Which of ``points_N3`` (world, m) do not project inside ``camera``'s square image (bool [N])."""
    import mujoco

    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam < 0:
        raise ValueError(f"no camera {camera!r} in the model")
    # MuJoCo's camera frame (x right, y up, looking along -z) to image coordinates (u right, v down)
    rel = (np.asarray(points_N3, dtype=np.float64) - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)
    depth = -rel[:, 2]
    f = 0.5 * image_size / np.tan(np.radians(model.cam_fovy[cam]) / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = 0.5 * image_size + f * rel[:, 0] / depth
        v = 0.5 * image_size - f * rel[:, 1] / depth
    return ~((depth > 0) & (u >= 0) & (u < image_size) & (v >= 0) & (v < image_size))


def props_out_of_view(sim, allowed: tuple[str, ...], bounds, image_size: int = 128, camera: str = "front") -> list[str]:
    """Names of the task's prop geoms (``Sim.task_geoms``, but those starting with one of ``allowed``) whose centres
    fall outside ``camera``'s image or the box ``bounds`` (x0, y0, z0, x1, y1, z1)."""
    import mujoco

    m, d = sim.model, sim.data
    names = {g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom {g}" for g in sim.task_geoms}
    geoms = [g for g, n in names.items() if not n.startswith(tuple(allowed))]
    if not geoms:
        return []
    pts, b = d.geom_xpos[geoms], np.asarray(bounds, dtype=np.float64)
    out = outside_view(m, d, camera, pts, image_size) | ~((pts >= b[:3]) & (pts <= b[3:])).all(-1)
    return [names[g] for g, o in zip(geoms, out, strict=True) if o]

