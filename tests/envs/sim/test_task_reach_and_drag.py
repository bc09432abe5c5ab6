"""reach_and_drag specifics: RLBench colours per variation, overlap success, friction-held stick, distractor variant."""

import mujoco
import numpy as np
import pytest
from nsactor.envs import make_env
from nsactor.envs.registry import eval_only_tasks, training_tasks
from nsactor.envs.sim.tasks.reach_and_drag import CUBE_HALF, RLBENCH_COLORS, SQUARES, TASKS, ReachAndDragDistractor
from nsactor.envs.sim.tools import relative_pose


@pytest.fixture(scope="module")
def env():
    e = make_env("reach_and_drag", cameras=(), nerf_views=0)
    yield e
    e.close()


def test_rlbench_colours_colour_target_and_distractors(env):
    assert len(RLBENCH_COLORS) == 20
    assert env.task.variation_names == tuple(name for name, _ in RLBENCH_COLORS)
    for v in (0, 13, 19):
        env.reset_scene(5, variation=v)
        got = [env.sim.model.geom_rgba[env.sim.geoms_with_prefix(f"square_{i}/")[0], :3] for i in range(4)]
        want = [RLBENCH_COLORS[(v + k) % 20][1] for k in (0, 5, 6, 7)]
        np.testing.assert_allclose(got, want)
    assert env.task.instructions(3)[0] == "use the stick to drag the cube onto the green target"


def test_success_is_any_overlap_with_the_target_volume(env):
    env.reset_scene(6)
    sim, task = env.sim, env.task

    def cube_at(x, y):
        sim.set_free_pose("cube/", *task.to_world(sim, (x, y, CUBE_HALF)))
        sim.forward()
        return task.success(sim)

    tx, ty = SQUARES[0]
    assert cube_at(tx, ty)
    assert cube_at(tx + 0.085, ty)  # cube half 4 cm + volume half 5 cm: any overlap counts
    assert not cube_at(tx + 0.095, ty)
    assert not any(cube_at(x, y) for x, y in SQUARES[1:])


def test_stick_is_lifted_by_a_friction_grasp(env):
    assert not env.executor.config.magic_grasp
    env.reset_scene(7)
    base = env.sim.body_pose(env.task.BASE)
    z0 = relative_pose(base, env.sim.body_pose("stick/"))[0][2]
    for kf in env.expert_plan[:3]:  # approach, grasp, lift
        env.executor.execute(kf)
    weld = mujoco.mj_name2id(env.sim.model, mujoco.mjtObj.mjOBJ_EQUALITY, "magic_stick")
    assert weld >= 0 and not env.sim.data.eq_active[weld]  # no magic attach
    assert env.sim.grasping("stick/")
    assert relative_pose(base, env.sim.body_pose("stick/"))[0][2] > z0 + 0.05


def test_distractor_variant_adds_a_second_cube_and_keeps_the_expert():
    assert ReachAndDragDistractor in TASKS and ReachAndDragDistractor.eval_only
    assert "reach_and_drag_distractor" in eval_only_tasks() and "reach_and_drag_distractor" not in training_tasks()
    plain = make_env("reach_and_drag", cameras=(), nerf_views=0)
    env = make_env("reach_and_drag_distractor", cameras=(), nerf_views=0)
    try:
        plain.reset_scene(11)
        env.reset_scene(11)
        assert env.variation == plain.variation
        for a, b in zip(plain.expert_plan, env.expert_plan, strict=True):
            np.testing.assert_allclose(a.position, b.position, atol=1e-4)
        start = env.sim.body_pose("cube_1/")[0]
        assert not env.sim.overlaps("cube_1/", "success0")
        for kf in env.expert_plan:
            env.executor.execute(kf)
        assert env.task.success(env.sim)
        assert np.linalg.norm(env.sim.body_pose("cube_1/")[0] - start) < 0.005  # the expert left it alone
    finally:
        plain.close()
        env.close()
