"""Conventions shared by the model modules and the simulator: a leaf module that imports nothing.

``nsactor.envs.geometry`` re-exports these, so both sides of the project read one definition and ``modules/``
never imports ``nsactor.envs``.
"""

# PerAct / GNFactor scene bounds (x_min, y_min, z_min, x_max, y_max, z_max), metres, world frame.
SCENE_BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)
ROTATION_RESOLUTION_DEG = 5  # PerAct `rotation_resolution`: 72 bins per Euler axis
NUM_ROTATION_BINS = 360 // ROTATION_RESOLUTION_DEG
