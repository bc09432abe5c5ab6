"""The table-top arena: floor, table, lights, the four RLBench cameras and a ring of neural-field views.

Static camera poses of RLBench live in its ``task_design.ttt`` which is not public in readable form, so the
poses below are our own, chosen to match the description in ``rlbench-tasks.md`` §C (front: beyond the far end
of the table looking back at the robot; shoulders: above and behind the robot on each side; wrist: on the hand,
60 deg FOV) and so that the front view covers the whole PerAct scene bounds at table height.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from dm_control import mjcf

from ..geometry import SCENE_BOUNDS, look_at, matrix_to_quat

TABLE_HEIGHT = 0.752  # RLBench: every task base sits at z = 0.752
TABLE_HALF_SIZE = (0.75, 0.9, 0.02)
TABLE_CENTER_XY = (0.2, 0.0)
ROBOT_BASE_POS = (-0.27, 0.0, TABLE_HEIGHT)  # RLBench: joint-1 axis at about (-0.268, -0.006) on the table

# Rendering near/far planes are expressed in model.stat.extent units; we fix extent = 1 so they are metres.
Z_NEAR = 0.01
Z_FAR = 10.0


@dataclass(frozen=True)
class CameraSpec:
    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy: float = 45.0


POLICY_CAMERAS = ("front", "left_shoulder", "right_shoulder", "wrist")

STATIC_CAMERAS = (
    CameraSpec("front", eye=(1.5, 0.0, 1.8), target=(0.2, 0.0, 0.95), fovy=50.0),
    CameraSpec("left_shoulder", eye=(-0.45, 0.62, 1.72), target=(0.35, -0.05, 0.78), fovy=50.0),
    CameraSpec("right_shoulder", eye=(-0.45, -0.62, 1.72), target=(0.35, 0.05, 0.78), fovy=50.0),
)
# RLBench's fifth camera: stored in its datasets, used by no policy here (only the RLBench exporter renders it).
# Pose of RLBench's cam_overhead as found in PerAct's data (rlbench-format.md section 3.3: eye (-0.175, 0, 2.43),
# optical axis (0.423, 0, -0.906), 40 deg field of view); the target is where that axis meets the table.
OVERHEAD_CAMERA = CameraSpec("overhead", eye=(-0.175, 0.0, 2.43), target=(0.609, 0.0, 0.75), fovy=40.0)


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
