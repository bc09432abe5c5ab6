"""``PandaKeyframeEnv``: one registered task as a TorchRL environment where one step executes one keyframe.

Observations (see :mod:`nsactor.envs.keys` for every key and shape): RGB-D, intrinsics, extrinsics and world
point clouds of the policy cameras; optionally the ring of neural-field views (RGB, depth, poses, semantics);
proprioception (PerAct's low-dim state), the TCP pose, the instruction, task name/id and variation, the privileged
next expert keyframe, and the outcome flags of the last execution. Reward is 1 on success; ``terminated`` on
success, ``truncated`` after ``max_keyframes`` steps (RLBench/PerAct evaluation: 25).
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from dm_control import mjcf
from tensordict import NonTensorData, TensorDict, TensorDictBase
from torchrl.data import Bounded, BoundedContinuous, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from . import keys as K
from .geometry import SCENE_BOUNDS
from .sim.arena import POLICY_CAMERAS, ROBOT_BASE_POS, ArenaConfig, build_arena, nerf_ring, props_out_of_view
from .sim.execution import ExecutionConfig, KeyframeExecutor, Outcome
from .sim.ik import PandaIK
from .sim.props import yaw_quat
from .sim.rendering import MultiCameraRenderer, depth_to_points
from .sim.robot import FINGER_MAX, HOME_QPOS, NAMES, build_panda
from .sim.scene import ROBOT_PREFIX, Sim
from .sim.task import Keyframe, Task

_CAMERA_MJCF_NAME = {"wrist": ROBOT_PREFIX + NAMES.wrist_camera}
# Distal robot geoms checked by the collision-aware planner (the proximal links cannot reach the table).
_ROBOT_COLLISION_BODIES = ("link5", "link6", "link7", "hand", "left_finger", "right_finger")
_SCALAR_JOINTS = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


class _KeepSubclass(type(BoundedContinuous)):
    # torchrl's Bounded metaclass resets every instance's class to BoundedContinuous; keep ours
    def __call__(cls, *args, **kwargs):
        instance = super().__call__(*args, **kwargs)
        instance.__class__ = cls
        return instance


class UnitQuaternion(BoundedContinuous, metaclass=_KeepSubclass):
    """A ``[-1, 1]^4`` spec whose random samples are unit quaternions, so ``rand_action`` of any wrapper
    (``ParallelEnv``, ``check_env_specs``) gives valid keyframes; a raw uniform sample would be rejected as
    malformed."""

    def rand(self, shape=None) -> torch.Tensor:
        shape = torch.Size(shape or ())
        q = torch.randn((*shape, *self.shape), dtype=self.dtype, device=self.device)
        return q / q.norm(dim=-1, keepdim=True)


def _float(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


def keyframe_action(kf: Keyframe) -> dict[str, torch.Tensor]:
    """A keyframe as the action fields (what the expert's ``("expert", ...)`` entries and DAgger labels hold)."""
    return {
        K.POSITION: _float(kf.position),
        K.QUATERNION: _float(kf.quaternion),
        K.GRIPPER_OPEN: torch.tensor([int(kf.gripper_open)], dtype=torch.int64),
        K.IGNORE_COLLISIONS: torch.tensor([int(kf.ignore_collisions)], dtype=torch.int64),
    }


class PandaKeyframeEnv(EnvBase):
    """A keyframe-action MuJoCo task env.

    Args:
        task: a :class:`~nsactor.envs.sim.task.Task` instance (use :func:`nsactor.envs.make_env` for names).
        image_size: height = width of every camera image (RLBench: 128).
        cameras: policy cameras to render (subset of ``front, left_shoulder, right_shoulder, wrist``).
        nerf_views: number of extra neural-field views (0 disables them; 19 in the paper's simulation).
        nerf_image_size: image size of the extra views (default: ``image_size``).
        nerf_semantics: also render per-pixel semantic labels of the extra views (for the feature teacher).
        max_keyframes: keyframe budget per episode (``truncated`` after it).
        execution: keyframe execution settings (speeds, tolerances, magic grasp option).
        variation: force a variation index (default: sampled uniformly per episode).
        instruction_index: which RLBench template to use (0 = the first, as PerAct/GNFactor do).
        seed: seed of the env's generator (episode seeds are drawn from it unless a reset passes one).
        augment_every: if > 0, PerAct's demo augmentation: every ``augment_every``-th dense frame recorded while a
            keyframe executes is also observed (policy cameras, proprio, TCP pose) and returned in the step output
            under ``("augment", ...)`` with ``augment_slots`` fixed slots and a ``valid`` mask (PerAct: every 10th).
        augment_slots: slots per step for those frames (extra frames are subsampled evenly).
        variations_per_scene: place a seed's scene only where the expert's plans of this many variations (the
            seed's own and the next ones) are all feasible, so that ``reset_scene(seed, variation_offset=k)`` for
            ``k`` below it gives one layout under different instructions (variation-paired demos; 1: RLBench's rule,
            the episode's own plan only).
    """

    def __init__(
        self,
        task: Task,
        *,
        image_size: int = 128,
        cameras: Sequence[str] = POLICY_CAMERAS,
        nerf_views: int = 19,
        nerf_image_size: int | None = None,
        nerf_semantics: bool = True,
        max_keyframes: int = 25,
        execution: ExecutionConfig | None = None,
        variation: int | None = None,
        instruction_index: int = 0,
        seed: int | None = None,
        augment_every: int = 0,
        augment_slots: int = 4,
        variations_per_scene: int = 1,
        task_id: int = 0,
        device: str | torch.device = "cpu",
    ):
        super().__init__(device=device, batch_size=torch.Size([]))
        if not isinstance(task, Task):
            raise TypeError(f"task must be a Task instance, got {type(task).__name__}")
        unknown = [c for c in cameras if c not in POLICY_CAMERAS]
        if unknown:
            raise ValueError(f"unknown cameras {unknown}; expected a subset of {POLICY_CAMERAS}")
        if image_size <= 0 or nerf_views < 0 or max_keyframes <= 0:
            raise ValueError(f"image_size ({image_size}) and max_keyframes ({max_keyframes}) must be > 0, "
                             f"nerf_views ({nerf_views}) >= 0")
        if variation is not None:
            task._check_variation(variation)
        self.task = task
        self.task_id = int(task_id)
        self.image_size = int(image_size)
        self.cameras = tuple(cameras)
        self.nerf_views = int(nerf_views)
        self.nerf_image_size = int(nerf_image_size or image_size)
        self.nerf_semantics = bool(nerf_semantics)
        self.max_keyframes = int(max_keyframes)
        self.fixed_variation = variation
        if int(variations_per_scene) != variations_per_scene or variations_per_scene < 1:
            raise ValueError(f"variations_per_scene must be an int >= 1, got {variations_per_scene!r}")
        # a scene is placed only where the plans of this many variations (the seed's own and the next) are all
        # feasible, so that every variation_offset below it gives the same layout (variation-paired demos)
        self.variations_per_scene = int(variations_per_scene)
        self.instruction_index = int(instruction_index)
        self.augment_every = int(augment_every)
        self.augment_slots = int(augment_slots)
        self._rng = np.random.default_rng(seed)

        self._build_scene(execution or ExecutionConfig())
        self._make_specs()

        self.variation = 0
        self.instruction = ""
        self.episode_seed = 0
        self.keyframe_index = 0
        self.expert_plan: list[Keyframe] = []
        self.last_outcome = Outcome()
        self._augment_frames: list[tuple[int, TensorDict]] = []

    # --- scene ------------------------------------------------------------------------------
    def _build_scene(self, execution: ExecutionConfig) -> None:
        arena = build_arena(ArenaConfig(nerf_views=self.nerf_views))
        arena.visual.__getattr__("global").offwidth = max(640, self.image_size, self.nerf_image_size)
        arena.visual.__getattr__("global").offheight = max(480, self.image_size, self.nerf_image_size)
        panda = build_panda()
        frame = arena.worldbody.attach(panda)
        frame.pos = ROBOT_BASE_POS
        base = arena.worldbody.add("body", name=Task.BASE, pos=(0.25, 0.0, 0.752))
        self.task.build(arena, base)
        hand = panda.find("body", NAMES.hand_body)
        for obj in self.task.graspables:
            arena.equality.add("weld", name=f"magic_{obj}", body1=hand, body2=arena.find("attachment_frame", obj),
                               active=False, solref=(0.01, 1.0))
        self.mjcf_model = arena
        self.physics = mjcf.Physics.from_mjcf_model(arena)
        self.sim = Sim(self.physics)
        m = self.sim.model

        robot_geoms = [g for b in _ROBOT_COLLISION_BODIES for g in self.sim.body_geoms(ROBOT_PREFIX + b, subtree=False)]
        robot_geoms = [g for g in robot_geoms if m.geom_contype[g] or m.geom_conaffinity[g]]
        obstacles = [self.sim.geom_id("table_top")]
        for body in self.task.static_obstacles():
            obstacles += [g for g in self.sim.body_geoms(body) if m.geom_contype[g] or m.geom_conaffinity[g]]
        self.ik = PandaIK(m, [ROBOT_PREFIX + j for j in NAMES.joints], ROBOT_PREFIX + NAMES.tcp_site,
                          robot_collision_geoms=robot_geoms, obstacle_geoms=obstacles)
        self.executor = KeyframeExecutor(self.sim, self.ik, obstacles, execution)
        if self.task.graspables:
            self.executor.register_graspable_welds(
                {f"{obj}/": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"magic_{obj}")
                 for obj in self.task.graspables}
            )
        if self.augment_every > 0:
            self.executor.on_record = self._on_record

        self._renderer: MultiCameraRenderer | None = None
        self._nerf_renderer: MultiCameraRenderer | None = None
        self._camera_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, _CAMERA_MJCF_NAME.get(c, c))
                            for c in self.cameras]
        self._nerf_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, s.name) for s in nerf_ring(self.nerf_views)]
        self._build_semantics()

    def _build_semantics(self) -> None:
        """Semantic label per geom: 'robot', 'table', 'floor', or the prop's model name in words."""
        m = self.sim.model
        names = []
        for g in range(m.ngeom):
            full = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            if full.startswith(ROBOT_PREFIX):
                names.append("robot")
            elif full.startswith("table"):
                names.append("table")
            elif full == "floor":
                names.append("floor")
            else:
                label = full.split("/")[0] if "/" in full else full
                names.append(label.rstrip("_0123456789").replace("_", " ") or "object")
        self.semantic_labels: list[str] = sorted(set(names))
        index = {n: i for i, n in enumerate(self.semantic_labels)}
        self._geom_semantic = np.array([index[n] for n in names] + [-1], dtype=np.int64)  # last entry: background

    def _renderers(self) -> tuple[MultiCameraRenderer, MultiCameraRenderer | None]:
        # Created lazily in the process that renders (ParallelEnv workers build their own GL contexts).
        if self._renderer is None:
            self._renderer = MultiCameraRenderer(self.sim.model, self.image_size, self.image_size)
            if self.nerf_views:
                if self.nerf_image_size == self.image_size:
                    self._nerf_renderer = self._renderer
                else:
                    self._nerf_renderer = MultiCameraRenderer(self.sim.model, self.nerf_image_size,
                                                              self.nerf_image_size)
        return self._renderer, self._nerf_renderer

    # --- specs -------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        H = self.image_size
        cams = {}
        for c in self.cameras:
            cams[c] = Composite(
                {
                    K.RGB: Bounded(0, 255, shape=(H, H, 3), dtype=torch.uint8),
                    K.DEPTH: Unbounded(shape=(H, H), dtype=torch.float32),
                    K.INTRINSICS: Unbounded(shape=(3, 3), dtype=torch.float32),
                    K.EXTRINSICS: Unbounded(shape=(4, 4), dtype=torch.float32),
                    K.POINTS: Unbounded(shape=(H, H, 3), dtype=torch.float32),
                }
            )
        obs = {
            K.CAMERAS: Composite(cams),
            K.PROPRIO: Unbounded(shape=(K.PROPRIO_DIM,), dtype=torch.float32),
            K.EE_POSE: Unbounded(shape=(7,), dtype=torch.float32),
            K.JOINT_POSITIONS: Unbounded(shape=(7,), dtype=torch.float32),
            K.INSTRUCTION: NonTensor(shape=(), example_data="instruction"),
            K.TASK: NonTensor(shape=(), example_data=self.task.name),
            K.TASK_ID: Unbounded(shape=(1,), dtype=torch.int64),
            K.VARIATION: Unbounded(shape=(1,), dtype=torch.int64),
            K.KEYFRAME_INDEX: Unbounded(shape=(1,), dtype=torch.int64),
            K.EPISODE_SEED: Unbounded(shape=(1,), dtype=torch.int64),
            K.EXPERT: Composite(
                self._action_leaf_specs() | {K.EXPERT_VALID: Categorical(2, shape=(1,), dtype=torch.bool)}
            ),
            K.SUCCESS: Categorical(2, shape=(1,), dtype=torch.bool),
            K.GOAL_POS_ERROR: Unbounded(shape=(1,), dtype=torch.float32),
            K.GOAL_ROT_ERROR: Unbounded(shape=(1,), dtype=torch.float32),
        }
        for flag in K.FAILURE_FLAGS:
            obs[flag] = Categorical(2, shape=(1,), dtype=torch.bool)
        if self.nerf_views:
            V, Hn = self.nerf_views, self.nerf_image_size
            nerf = {
                K.RGB: Bounded(0, 255, shape=(V, Hn, Hn, 3), dtype=torch.uint8),
                K.DEPTH: Unbounded(shape=(V, Hn, Hn), dtype=torch.float32),
                K.INTRINSICS: Unbounded(shape=(V, 3, 3), dtype=torch.float32),
                K.EXTRINSICS: Unbounded(shape=(V, 4, 4), dtype=torch.float32),
            }
            if self.nerf_semantics:
                nerf[K.SEMANTIC] = Unbounded(shape=(V, Hn, Hn), dtype=torch.int64)
            obs[K.NERF] = Composite(nerf)
        if self.augment_every > 0:
            frame = Composite({k: obs[k] for k in (K.CAMERAS, K.PROPRIO, K.EE_POSE, K.JOINT_POSITIONS)})
            frame[K.AUGMENT_VALID] = Categorical(2, shape=(), dtype=torch.bool)
            obs[K.AUGMENT] = frame.expand(self.augment_slots)
            self._augment_template = frame.zero().exclude(K.AUGMENT_VALID)
        self.observation_spec = Composite(obs)
        self.action_spec = Composite({K.ACTION: Composite(self._action_leaf_specs())})
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        self.done_spec = Composite(
            {k: Categorical(2, shape=(1,), dtype=torch.bool) for k in (K.DONE, K.TERMINATED, K.TRUNCATED)}
        )

    @staticmethod
    def _action_leaf_specs() -> dict:
        b = torch.tensor(SCENE_BOUNDS, dtype=torch.float32)
        return {
            K.POSITION: Bounded(b[:3], b[3:], shape=(3,), dtype=torch.float32),
            K.QUATERNION: UnitQuaternion(-1.0, 1.0, shape=(4,), dtype=torch.float32),
            K.GRIPPER_OPEN: Categorical(2, shape=(1,), dtype=torch.int64),
            K.IGNORE_COLLISIONS: Categorical(2, shape=(1,), dtype=torch.int64),
        }

    # --- reset / step -----------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seed = kwargs.get("seed")
        if seed is None and tensordict is not None and K.EPISODE_SEED in tensordict.keys():
            s = int(tensordict[K.EPISODE_SEED].reshape(-1)[0])
            seed = s if s >= 0 else None
        if seed is None:
            seed = int(self._rng.integers(2**62))
        offset = kwargs.get("variation_offset", 0)
        if tensordict is not None and K.VARIATION_OFFSET in tensordict.keys():
            offset = int(tensordict[K.VARIATION_OFFSET].reshape(-1)[0])
        self.reset_scene(seed, variation_offset=offset)
        return self._observe(reward=None, done=False, success=False)

    def scene_variation(self, seed: int) -> int:
        """The variation episode ``seed`` draws (the first number of its generator, as ``reset_scene`` draws it)."""
        return self.task.sample_variation(np.random.default_rng(int(seed)))

    def reset_scene(self, seed: int, variation: int | None = None, variation_offset: int = 0) -> None:
        """Place the task for episode ``seed`` (deterministic: the same seed always gives the same scene).

        ``variation`` forces a variation (the layout then differs from the seed's own, as the variation is not drawn);
        ``variation_offset`` keeps the seed's layout and takes the variation ``offset`` after the seed's own (mod the
        task's count): the same scene under another instruction (variation-paired demos, ``data.variations_per_scene``).
        """
        if int(variation_offset) != variation_offset or variation_offset < 0:
            raise ValueError(f"variation_offset must be an int >= 0, got {variation_offset!r}")
        if variation_offset and (variation is not None or self.fixed_variation is not None):
            raise ValueError(f"variation_offset ({variation_offset}) needs the seed's own variation; this env has a "
                             f"forced variation ({variation if variation is not None else self.fixed_variation})")
        self.episode_seed = int(seed)
        rng = np.random.default_rng(self.episode_seed)
        var = variation if variation is not None else self.fixed_variation
        self.variation = int(var) if var is not None else self.task.sample_variation(rng)
        own = self.variation if var is None else None  # the seed's own variation (None: a forced one)
        if variation_offset:
            self.variation = (self.variation + int(variation_offset)) % self.task.num_variations
        self.task._check_variation(self.variation)
        self.task.variation = self.variation
        sim = self.sim
        for _ in range(self.task.max_placement_attempts):
            self._reset_robot()
            pos, yaw = self.task.sample_base_pose(rng)
            sim.set_body_pose(Task.BASE, pos, yaw_quat(yaw))
            sim.forward()
            self.task.init_episode(sim, self.variation, rng)
            sim.forward()
            # RLBench steps the scene 10 times before an episode starts so objects settle.
            mujoco.mj_step(sim.model, sim.data, nstep=50)
            m = sim.model
            sim.initial_joint_qpos = {
                mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j): float(sim.data.qpos[m.jnt_qposadr[j]])
                for j in range(m.njnt) if int(m.jnt_type[j]) in _SCALAR_JOINTS
            }
            self.expert_plan = self.task.expert_keyframes(sim)
            if not self.out_of_view() and self._feasible(self.expert_plan) and self._paired_feasible(own):
                break
        self.instruction = self.task.instructions(self.variation)[self.instruction_index]
        self.keyframe_index = 0
        self.last_outcome = Outcome()
        self.executor._blowup_warnings = self.executor._instability_warnings()
        self.executor.recording = type(self.executor.recording)()
        self._augment_frames = []
        self.executor.recording.append(sim)

    def out_of_view(self) -> list[str]:
        """The task's prop geoms whose centres leave the front image or the scene bounds (such a placement is redrawn;
        ``Task.out_of_view_ok`` names the parts allowed out)."""
        return props_out_of_view(self.sim, self.task.out_of_view_ok, SCENE_BOUNDS, self.image_size)

    def _reset_robot(self) -> None:
        m, d = self.sim.model, self.sim.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.sim.arm_qpos_adr] = HOME_QPOS
        d.qpos[self.sim.finger_qpos_adr] = FINGER_MAX
        d.ctrl[self.sim.arm_actuators] = HOME_QPOS
        d.ctrl[self.sim.gripper_actuator] = FINGER_MAX
        d.eq_active[:] = m.eq_active0
        for eq in self.executor._graspable_welds.values():
            d.eq_active[eq] = 0
        self.sim.gripper_open_cmd = 1
        mujoco.mj_forward(m, d)

    def _paired_feasible(self, own: int | None) -> bool:
        """With ``variations_per_scene`` > 1 (and the seed's own variation): the plans of the variations ``own`` ..
        ``own + m - 1`` are all feasible in the placed scene (the episode's own plan is checked by the caller)."""
        m = min(self.variations_per_scene, self.task.num_variations)
        if own is None or m == 1:
            return True
        return all(self._feasible(self.expert_plan_under(v))
                   for v in ((own + k) % self.task.num_variations for k in range(m)) if v != self.variation)

    def expert_plan_under(self, variation: int) -> list[Keyframe]:
        """The expert's plan on the placed scene as it is, under ``variation`` (the episode's own stays set): where
        another instruction would send the expert in this very scene (paired demos, ``recipes/diagnose.py``)."""
        self.task._check_variation(variation)
        try:
            self.task.variation = int(variation)
            return self.task.expert_keyframes(self.sim)
        finally:
            self.task.variation = self.variation

    def _feasible(self, plan: list[Keyframe]) -> bool:
        """RLBench rejects placements whose waypoints fail IK or path planning with collisions ignored.

        Every goal must have an IK solution; straight (``ignore_collisions``) moves, the contact moves, must be
        trackable along the line (within 1 cm) from the previous goal's configuration.
        """
        q = self.sim.data.qpos.copy()
        start = self.sim.tcp_pose()
        for kf in plan:
            if not np.all(np.isfinite(kf.position)):
                return False
            if kf.ignore_collisions:
                poses = self.executor.plan_cartesian(kf, False, start=start)
                _, res = self.ik.track(q, poses, avoid_collisions=False)
                ok = res.converged and res.path_error < 0.01
            else:
                res = self.ik.solve(q, kf.position, kf.quaternion, max_iters=200)
                ok = res.converged
            if not ok:
                return False
            q = q.copy()
            q[self.sim.arm_qpos_adr] = res.q
            start = (kf.position, kf.quaternion)
        return True

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        kf = self.parse_action(tensordict)
        self.last_outcome = self.executor.execute(kf)
        self.keyframe_index += 1
        success = bool(self.task.success(self.sim))
        return self._observe(reward=float(success), done=success, success=success)

    @staticmethod
    def parse_action(tensordict: TensorDictBase) -> Keyframe:
        """Validate the action fields; malformed actions raise ``ValueError`` naming the field."""
        def field(name, shape, floating):
            try:
                x = tensordict[K.ACTION, name]
            except KeyError:
                raise ValueError(f"action field {name!r} is missing; expected keys {K.ACTION_FIELDS}") from None
            x = torch.as_tensor(x)
            if tuple(x.shape) != shape:
                raise ValueError(f"action field {name!r} has shape {tuple(x.shape)}, expected {shape}")
            if floating and not x.is_floating_point():
                raise ValueError(f"action field {name!r} has dtype {x.dtype}, expected a floating point dtype")
            if not floating and (x.is_floating_point() or x.is_complex()):
                raise ValueError(f"action field {name!r} has dtype {x.dtype}, expected an integer or bool dtype")
            x = x.detach().cpu().double().numpy()
            if not np.all(np.isfinite(x)):
                raise ValueError(f"action field {name!r} contains NaN or inf: {x.tolist()}")
            return x

        pos = field(K.POSITION, (3,), True)
        quat = field(K.QUATERNION, (4,), True)
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"action field {K.QUATERNION!r} must be a unit quaternion (wxyz), got norm {norm:.4f}")
        flags = {}
        for name in (K.GRIPPER_OPEN, K.IGNORE_COLLISIONS):
            v = field(name, (1,), False)
            if v[0] not in (0.0, 1.0):
                raise ValueError(f"action field {name!r} must be 0 or 1, got {v[0]:g}")
            flags[name] = int(v[0])
        return Keyframe(pos, quat, flags[K.GRIPPER_OPEN], flags[K.IGNORE_COLLISIONS])

    # --- observation -------------------------------------------------------------------------
    def _on_record(self, frame_index: int) -> None:
        if frame_index % self.augment_every == 0:
            self._augment_frames.append((frame_index, self._frame_observation()))

    def _frame_observation(self) -> TensorDict:
        pos, quat = self.sim.tcp_pose()
        return TensorDict(
            {
                K.CAMERAS: self._camera_observation(),
                K.PROPRIO: torch.from_numpy(self.proprio()),
                K.EE_POSE: _float(np.concatenate([pos, quat])),
                K.JOINT_POSITIONS: _float(self.sim.arm_qpos()),
            },
            batch_size=[],
        )

    def _augment_observation(self) -> TensorDict:
        """The frames captured during the last keyframe (not its final frame), in ``augment_slots`` slots."""
        last = len(self.executor.recording) - 1
        frames = [td for i, td in self._augment_frames if i != last]
        self._augment_frames = []
        if len(frames) > self.augment_slots:
            keep = np.linspace(0, len(frames) - 1, self.augment_slots).round().astype(int)
            frames = [frames[i] for i in keep]
        template = self._augment_template
        slots = [frames[i] if i < len(frames) else template for i in range(self.augment_slots)]
        out = torch.stack(slots)
        out[K.AUGMENT_VALID] = torch.arange(self.augment_slots) < len(frames)
        return out

    def _camera_observation(self) -> TensorDict:
        if not self.cameras:  # e.g. expert checks: no rendering at all
            return TensorDict({}, batch_size=[])
        self.sim.forward()
        renderer, _ = self._renderers()
        frames = renderer.render(self.sim.data, self._camera_ids)
        cams = {}
        for name, f in zip(self.cameras, frames, strict=True):
            cams[name] = {
                K.RGB: torch.from_numpy(f.rgb),
                K.DEPTH: torch.from_numpy(f.depth),
                K.INTRINSICS: torch.from_numpy(f.intrinsics),
                K.EXTRINSICS: torch.from_numpy(f.extrinsics),
                K.POINTS: torch.from_numpy(depth_to_points(f.depth, f.intrinsics, f.extrinsics)),
            }
        return TensorDict(cams, batch_size=[])

    def _nerf_observation(self) -> TensorDict:
        _, renderer = self._renderers()
        frames = renderer.render(self.sim.data, self._nerf_ids, segmentation=self.nerf_semantics)
        out = {
            K.RGB: torch.from_numpy(np.stack([f.rgb for f in frames])),
            K.DEPTH: torch.from_numpy(np.stack([f.depth for f in frames])),
            K.INTRINSICS: torch.from_numpy(np.stack([f.intrinsics for f in frames])),
            K.EXTRINSICS: torch.from_numpy(np.stack([f.extrinsics for f in frames])),
        }
        if self.nerf_semantics:
            seg = np.stack([f.segmentation for f in frames])
            out[K.SEMANTIC] = torch.from_numpy(self._geom_semantic[seg])
        return TensorDict(out, batch_size=[])

    def proprio(self) -> np.ndarray:
        fingers = np.clip(self.sim.finger_qpos(), 0.0, FINGER_MAX)
        # PerAct time feature: (1 - i / (episode_length - 1)) * 2 - 1, from +1 at the start to -1 at the end.
        t = (1.0 - self.keyframe_index / max(self.max_keyframes - 1, 1)) * 2.0 - 1.0
        return np.array([self.sim.gripper_open_cmd, fingers[0], fingers[1], t], dtype=np.float32)

    def _expert_td(self) -> dict:
        if self.keyframe_index < len(self.expert_plan):
            kf = self.expert_plan[self.keyframe_index]
            valid = True
        else:
            pos, quat = self.sim.tcp_pose()
            kf = Keyframe(np.clip(pos, SCENE_BOUNDS[:3], SCENE_BOUNDS[3:]), quat, self.sim.gripper_open_cmd, 1)
            valid = False
        return {**keyframe_action(kf), K.EXPERT_VALID: torch.tensor([valid])}

    def _observe(self, reward: float | None, done: bool, success: bool) -> TensorDict:
        pos, quat = self.sim.tcp_pose()
        o = self.last_outcome
        truncated = (not done) and self.keyframe_index >= self.max_keyframes
        td = TensorDict(
            {
                K.CAMERAS: self._camera_observation(),
                K.PROPRIO: torch.from_numpy(self.proprio()),
                K.EE_POSE: _float(np.concatenate([pos, quat])),
                K.JOINT_POSITIONS: _float(self.sim.arm_qpos()),
                K.TASK_ID: torch.tensor([self.task_id], dtype=torch.int64),
                K.VARIATION: torch.tensor([self.variation], dtype=torch.int64),
                K.KEYFRAME_INDEX: torch.tensor([self.keyframe_index], dtype=torch.int64),
                K.EPISODE_SEED: torch.tensor([self.episode_seed], dtype=torch.int64),
                K.EXPERT: self._expert_td(),
                K.SUCCESS: torch.tensor([success]),
                K.IK_FAILED: torch.tensor([o.ik_failed]),
                K.OUT_OF_WORKSPACE: torch.tensor([o.out_of_workspace]),
                K.UNSTABLE: torch.tensor([o.unstable]),
                K.EXEC_TIMEOUT: torch.tensor([o.exec_timeout]),
                K.GOAL_POS_ERROR: torch.tensor([0.0 if np.isnan(o.pos_error) else o.pos_error], dtype=torch.float32),
                K.GOAL_ROT_ERROR: torch.tensor([0.0 if np.isnan(o.rot_error) else o.rot_error], dtype=torch.float32),
                K.DONE: torch.tensor([done or truncated]),
                K.TERMINATED: torch.tensor([done]),
                K.TRUNCATED: torch.tensor([truncated]),
            },
            batch_size=[],
        )
        td[K.INSTRUCTION] = NonTensorData(self.instruction)
        td[K.TASK] = NonTensorData(self.task.name)
        if self.nerf_views:
            td[K.NERF] = self._nerf_observation()
        if self.augment_every > 0:
            td[K.AUGMENT] = self._augment_observation()
        if reward is not None:  # only steps carry a reward (TorchRL forbids it at reset)
            td[K.REWARD] = torch.tensor([reward], dtype=torch.float32)
        return td

    # --- introspection ------------------------------------------------------------------------
    @property
    def trajectory(self) -> dict[str, np.ndarray]:
        """Dense trajectory of the current episode (frames every ``execution.record_dt`` of sim time)."""
        return self.executor.recording.as_arrays()

    def close(self, *, raise_if_closed: bool = True) -> None:
        for r in {id(r): r for r in (self._renderer, self._nerf_renderer) if r is not None}.values():
            r.close()
        self._renderer = self._nerf_renderer = None
        super().close(raise_if_closed=raise_if_closed)
