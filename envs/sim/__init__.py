"""The MuJoCo world: the Panda, the arena and cameras, props and articulated parts, rendering, mink IK, keyframe
execution, the Task API and the tasks.

- ``robot.py`` (Panda MJCF), ``arena.py`` (table, lights, cameras), ``props.py`` / ``articulated.py`` (props, hinges
  and slides), ``scene.py`` (``Sim``: the task-facing view of a compiled scene: names, poses, contacts, RLBench's
  success primitives), ``rendering.py`` (RGB-D, segmentation, point clouds);
- ``ik.py`` (mink IK) and ``execution.py`` (``KeyframeExecutor``: one keyframe goal to a settled state);
- ``task.py`` (the Task API), ``tasks/`` (one file per task) and their shared mechanics ``placement.py``,
  ``skills.py``, ``tools.py``.

The TorchRL env that wraps it is ``nsactor.envs.env``; this package imports nothing from the data path.
"""
