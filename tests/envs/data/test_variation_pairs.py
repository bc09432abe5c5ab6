"""Variation-paired demos: one scene (layout) recorded under several of its task's variations, so that only the
instruction tells the target (``data.variations_per_scene``)."""

import numpy as np
import pytest
import torch
from nsactor.agents.training import dataset_dir
from nsactor.envs import keys as K
from nsactor.envs import make_env
from nsactor.envs.data import CollectionConfig, collect_demos, load_demos, read_metadata
from nsactor.envs.data.collection import paired_scene
from nsactor.envs.keys import EPISODE_ID
from nsactor.envs.sim.task import Task
from omegaconf import OmegaConf

SMALL = dict(cameras=("front",), image_size=32, nerf_views=0, nerf_image_size=16)


def test_paired_scene_maps_demo_indices_to_scenes_and_offsets():
    assert [paired_scene(i, 2, 4) for i in range(5)] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    assert [paired_scene(i, 3, 2) for i in range(4)] == [(0, 0), (0, 1), (1, 0), (1, 1)]  # at most the task's count
    assert [paired_scene(i, 2, 1) for i in range(3)] == [(0, 0), (1, 0), (2, 0)]  # one variation: a scene per demo
    assert [paired_scene(i, 1, 4) for i in range(3)] == [(0, 0), (1, 0), (2, 0)]


def test_an_offset_keeps_the_scene_and_names_the_next_variation():
    env = make_env("sweep_to_dustpan_of_size", variations_per_scene=2, **SMALL)
    seed = 12345
    env.reset_scene(seed)
    v0, base0, broom0 = env.variation, env.sim.body_pose(Task.BASE), env.sim.body_pose("broom/")
    plan0, instruction0 = env.expert_plan, env.instruction
    assert env.scene_variation(seed) == v0
    env.reset_scene(seed, variation_offset=1)
    assert env.variation == (v0 + 1) % 2 and env.instruction != instruction0
    for a, b in ((base0, env.sim.body_pose(Task.BASE)), (broom0, env.sim.body_pose("broom/"))):
        np.testing.assert_allclose(a[0], b[0], atol=1e-9)
        np.testing.assert_allclose(a[1], b[1], atol=1e-9)
    # the same grasp, a sweep toward the other pan
    np.testing.assert_allclose(plan0[1].position, env.expert_plan[1].position, atol=1e-6)
    assert np.linalg.norm(plan0[-1].position - env.expert_plan[-1].position) > 0.1
    # the reset tensordict carries it too; an offset of the task's count is the seed's own variation
    td = env.reset(_reset_td(seed, 2))
    assert int(td[K.VARIATION]) == v0
    with pytest.raises(ValueError, match="variation_offset must be an int >= 0"):
        env.reset_scene(seed, variation_offset=-1)
    with pytest.raises(ValueError, match="forced variation"):
        env.reset_scene(seed, variation=0, variation_offset=1)
    env.close()
    with pytest.raises(ValueError, match="variations_per_scene must be an int >= 1"):
        make_env("sweep_to_dustpan_of_size", variations_per_scene=0, **SMALL)


def test_paired_scenes_share_the_layout_where_a_variation_alone_would_be_placed_again():
    """Slide's seeds below place the block elsewhere for some variations (an infeasible push is redrawn); paired,
    every offset of a seed gets one layout, and the unpaired env keeps its scenes."""
    from nsactor.envs.seeding import episode_seeds

    task = "slide_block_to_color_target"
    seeds = episode_seeds(0, task, 12)
    plain, paired = make_env(task, **SMALL), make_env(task, variations_per_scene=4, **SMALL)
    moved = 0
    for s in seeds:
        plain_layouts, layouts = set(), set()
        for o in range(4):
            plain.reset_scene(s, variation_offset=o)
            plain_layouts.add(tuple(np.round(plain.sim.body_pose(Task.BASE)[0], 6)))
            paired.reset_scene(s, variation_offset=o)
            layouts.add(tuple(np.round(paired.sim.body_pose(Task.BASE)[0], 6)))
            assert paired.variation == (paired.scene_variation(s) + o) % 4
        assert len(layouts) == 1
        moved += len(plain_layouts) > 1
        plain.reset_scene(s)
        paired.reset_scene(s)
    assert moved >= 1  # the case pairing exists for (some seeds of this stream, measured)
    plain.close()
    paired.close()


def _reset_td(seed, offset):
    from tensordict import TensorDict

    return TensorDict({K.EPISODE_SEED: torch.tensor([seed]), K.VARIATION_OFFSET: torch.tensor([offset])},
                      batch_size=[])


def test_paired_collection_records_each_scene_under_two_variations(tmp_path):
    out = tmp_path / "demos"
    collect_demos(CollectionConfig(tasks=["phone_on_base", "slide_block_to_color_target"], demos_per_task=4,
                                   out=str(out), workers=1, seed=0, progress=False, variations_per_scene=2, **SMALL))
    meta = read_metadata(out)
    assert meta.collection["variations_per_scene"] == 2
    eps = {t: sorted((e for e in meta.episodes if e.task == t), key=lambda e: e.index)
           for t in ("phone_on_base", "slide_block_to_color_target")}
    assert len({e.seed for e in eps["phone_on_base"]}) == 4  # one variation: every demo its own scene
    slide = eps["slide_block_to_color_target"]
    assert [e.index for e in slide] == [0, 1, 2, 3]
    assert slide[0].seed == slide[1].seed != slide[2].seed == slide[3].seed
    for a, b in ((slide[0], slide[1]), (slide[2], slide[3])):
        assert b.variation == (a.variation + 1) % 4 and a.instruction != b.instruction
    ds = load_demos(out, keyframes_only=True, verify=True)
    rows = [ds.data[ds.data[EPISODE_ID].reshape(-1) == e.episode_id] for e in slide[:2]]
    # the first observation is the same scene; the labels end at different targets
    first = [r[0][K.CAMERAS, "front", K.RGB] for r in rows]
    assert torch.equal(first[0], first[1])
    ends = [r[-1][K.ACTION, K.POSITION] for r in rows]
    assert float((ends[0] - ends[1]).norm()) > 0.05
    # completing the dataset under another pairing rule is refused (its scenes would repeat)
    with pytest.raises(ValueError, match="variations_per_scene=2; completing them with 1"):
        collect_demos(CollectionConfig(tasks=["phone_on_base"], demos_per_task=5, out=str(out), workers=1, seed=0,
                                       progress=False, **SMALL))


def test_bad_pairing_settings_and_the_dataset_folder():
    with pytest.raises(ValueError, match="variations_per_scene must be an int >= 1"):
        CollectionConfig(tasks=["phone_on_base"], demos_per_task=1, out="x", variations_per_scene=0)
    data = OmegaConf.create({"dir": None, "root": "data", "cameras": ["front"], "image_size": 128,
                             "nerf_image_size": 64, "nerf_views": 0, "augment_every": 0})
    plain = dataset_dir(data, ["phone_on_base"], 10, 0)
    assert dataset_dir(OmegaConf.merge(data, {"variations_per_scene": 1}), ["phone_on_base"], 10, 0) == plain
    assert dataset_dir(OmegaConf.merge(data, {"variations_per_scene": 2}), ["phone_on_base"], 10, 0) != plain
