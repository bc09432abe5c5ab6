"""TensorDict keys, defined once for the whole project (env, dataset rows).

Everything that reads or writes a tensordict imports its keys from here (environment outputs,
dataset entries, actor and loss inputs). Shapes below are per environment (batch dims omitted);
``H, W`` are the camera image size, ``V`` the number of extra neural-field views.

Conventions:
- Quaternions are **wxyz** (MuJoCo and mink order) everywhere in this project. Converters to
  scipy/rerun (xyzw) live in :mod:`nsactor.envs.geometry`.
- Positions are metres in the world frame (z up, table top at ``TABLE_HEIGHT``).
- Extrinsics are 4x4 camera-to-world matrices in the OpenCV camera convention
  (x right, y down, z forward); intrinsics are 3x3 pinhole matrices in pixels.
"""

# --- observation: cameras ------------------------------------------------------------------
CAMERAS = "cameras"          # nested composite: (CAMERAS, <camera name>, <field>)
RGB = "rgb"                  # uint8 [H, W, 3]
DEPTH = "depth"              # float32 [H, W], metric depth along the optical axis
INTRINSICS = "intrinsics"    # float32 [3, 3]
EXTRINSICS = "extrinsics"    # float32 [4, 4], camera-to-world (OpenCV axes)
POINTS = "points"            # float32 [H, W, 3], world-frame point cloud of the depth image
SEMANTIC = "semantic"        # int64 [H, W], index into the global semantic vocabulary (-1: background)

# Extra views used only as neural-field supervision (never by the policy at test time).
NERF = "nerf"                # nested composite: (NERF, RGB) [V,H,W,3], (NERF, DEPTH) [V,H,W],
                             # (NERF, INTRINSICS) [V,3,3], (NERF, EXTRINSICS) [V,4,4], (NERF, SEMANTIC) [V,H,W]

# --- observation: robot and task -----------------------------------------------------------
PROPRIO = "proprio"          # float32 [4] (PerAct low-dim): gripper_open, left/right finger (m), time in [-1, 1]
PROPRIO_DIM = 4              # its size; the time is the last entry
EE_POSE = "ee_pose"          # float32 [7]: TCP position xyz + quaternion wxyz
JOINT_POSITIONS = "joint_positions"  # float32 [7]: arm joint angles (rad)
INSTRUCTION = "instruction"  # NonTensorData str (the first RLBench template of the variation by default)
TASK = "task"                # NonTensorData str, registered task name
TASK_ID = "task_id"          # int64 [1], index of the task in registry.ALL_TASKS
VARIATION = "variation"      # int64 [1]
KEYFRAME_INDEX = "keyframe_index"  # int64 [1], keyframes executed so far in this episode
EPISODE_SEED = "episode_seed"  # int64 [1]; the seed that generated this episode's scene. Put it in a reset
                               # tensordict to reproduce a scene (fixed evaluation episodes), else it is drawn
                               # from the env's generator (``env.set_seed``)
VARIATION_OFFSET = "variation_offset"  # int64 [1], reset input only: the seed's own variation + this (mod the
                                       # task's count), same layout (variation-paired demos)

# Privileged expert information: the next expert keyframe from simulator state, so a scripted
# expert can run as a TorchRL policy (:class:`nsactor.envs.experts.ExpertPolicy`).
EXPERT = "expert"            # nested composite with the ACTION fields below plus EXPERT_VALID
EXPERT_VALID = "valid"       # bool [1]; False once the expert has no keyframe left

# --- action: one keyframe (a gripper goal) -------------------------------------------------
ACTION = "action"            # nested composite
POSITION = "position"        # float32 [3], world frame, must lie inside WORKSPACE_BOUNDS
QUATERNION = "quaternion"    # float32 [4], wxyz, unit norm
GRIPPER_OPEN = "gripper_open"            # int64 [1] in {0, 1}
IGNORE_COLLISIONS = "ignore_collisions"  # int64 [1] in {0, 1}; 0 = collision-aware path

# --- step outcome --------------------------------------------------------------------------
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
SUCCESS = "success"          # bool [1]
# Honest failure flags of the last keyframe execution (bool [1] each); never raised as exceptions.
IK_FAILED = "ik_failed"              # IK did not converge to the goal within tolerance
OUT_OF_WORKSPACE = "out_of_workspace"  # goal position outside WORKSPACE_BOUNDS (not executed)
UNSTABLE = "unstable"                # physics produced NaN/inf or exploded; state was restored
EXEC_TIMEOUT = "exec_timeout"        # the arm did not settle at the goal within the time budget
GOAL_POS_ERROR = "goal_pos_error"    # float32 [1], metres between reached TCP and the goal
GOAL_ROT_ERROR = "goal_rot_error"    # float32 [1], degrees between reached TCP and the goal

# PerAct demo augmentation (env option ``augment_every``): intermediate frames of the last keyframe's execution,
# each paired (by the dataset writer) with the keyframe that was executing.
AUGMENT = "augment"          # composite [S slots]: (AUGMENT, CAMERAS, ...), PROPRIO, EE_POSE, JOINT_POSITIONS
AUGMENT_VALID = "valid"      # bool [S]

# --- dataset rows (``nsactor.envs.data``): stored next to the env keys above ---------------------
INSTRUCTION_ID = "instruction_id"  # int64 [1], index into the dataset's instructions.json (strings are not stored)
EPISODE_ID = "episode_id"    # int64 [1], the row's demo in the dataset's episode table
IS_KEYFRAME = "is_keyframe"  # bool [1]; False for PerAct demo-augmentation frames
NERF_VALID = "nerf_valid"    # bool [1]; False where the row has no extra views (augmentation frames)
ROT_BINS = "rot_bins"        # int64 [3], (ACTION, ROT_BINS): PerAct's discretized Euler label of the action

FAILURE_FLAGS = (IK_FAILED, OUT_OF_WORKSPACE, UNSTABLE, EXEC_TIMEOUT)
ACTION_FIELDS = (POSITION, QUATERNION, GRIPPER_OPEN, IGNORE_COLLISIONS)
