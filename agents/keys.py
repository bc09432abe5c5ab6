"""TensorDict keys written and read by the NSactor agent (actor, loss, dataset labels).

Environment/observation keys live in :mod:`nsactor.envs.keys`; this file adds the model-side ones.
Shapes omit the batch dim ``B``; ``D`` is the voxel grid size of the preset.
"""

# --- model inputs prepared from observations ----------------------------------------------
VOXELS = "voxels"                  # float32 [10, D, D, D], coarse voxel features (mean xyz, rgb, occupancy, index)
LANG_EMBEDDING = "lang_embedding"  # float32 [L], sentence embedding of the instruction (teacher-dependent L)
POINT_CLOUD = "point_cloud"        # float32 [N, 3], world points of the policy cameras (N = sum of H*W)
POINT_COLORS = "point_colors"      # float32 [N, 3], their colours in [0, 1]
TARGET_POSITION = "target_position"  # float32 [3], training only: the label position as teacher-forcing input
CURRENT_ROT_BINS = "current_rot_bins"  # int64 [3], PerAct bins of the gripper's current orientation (from ee_pose)

# --- encoder outputs (actor.encoder) ------------------------------------------------------
LANG_FEATURES = "lang_features"    # float32 [L], the instruction's embedding as every layer reads it (raw or whitened)
PROPRIO_FEATURES = "proprio_features"  # float32 [P], the proprio with the time input's sine/cosine code appended
CONDITION = "condition"            # float32 [cond_dim], FiLM condition MLP(lang, proprio); absent when cond_dim = 0
VOLUME = "volume"                  # float32 [C, D, D, D], the coarse feature volume v (the rendering loss reads it)

# --- refiner outputs (actor.refiner; predictor="var" only) --------------------------------
ACTION_FIELD = "action_field"      # float32 [C, D, D, D], the neural action field v + v_ns the heads read (paper)
VOLUME_NS = "volume_ns"            # float32 [C, D, D, D], the next-scale branch's refinement v_ns

# --- model outputs -----------------------------------------------------------------------
Q_TRANS = "q_trans"                # float32 [D, D, D], translation Q over the (coarse) voxel grid
Q_TRANS_FINE = "q_trans_fine"      # float32 [d, d, d], translation Q over the fine cube (coarse-to-fine cascade)
FINE_BOX = "fine_box"              # float32 [6], the fine cube (min xyz, max xyz), metres
Q_ROT = "q_rot"                    # float32 [3, 72], per-Euler-axis rotation Q
Q_OPEN = "q_open"                  # float32 [2], gripper open Q
Q_COLLIDE = "q_collide"            # float32 [2], ignore-collisions Q
TOKEN_LOGITS = "token_logits"      # float32 [L_tokens, V], next-scale transformer logits (auxiliary VAR loss)
TOKEN_TARGETS = "token_targets"    # int64 [L_tokens], observation token indices the transformer is trained on

# Discrete labels (computed from the continuous expert action at sample time, after augmentation).
LABEL = "label"                    # nested composite
TRANS_INDEX = "trans_index"        # int64 [3], voxel index of the goal position
ROT_BINS = "rot_bins"              # int64 [3], PerAct Euler bins
OPEN_LABEL = "gripper_open"        # int64 [1]
COLLIDE_LABEL = "ignore_collisions"  # int64 [1]

# --- loss outputs (named losses, TorchRL LossModule convention) --------------------------
LOSS_TRANS = "loss_trans"
LOSS_ROT = "loss_rot"
LOSS_OPEN = "loss_open"
LOSS_COLLIDE = "loss_collide"
LOSS_RECON = "loss_recon"
LOSS_TOKEN = "loss_token"
