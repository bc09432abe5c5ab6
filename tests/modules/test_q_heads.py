import numpy as np
import pytest
import torch
from nsactor.envs.geometry import (
    SCENE_BOUNDS,
    discrete_euler_to_quat,
    point_to_voxel_index,
    quat_to_discrete_euler,
    voxel_index_to_point,
)
from nsactor.modules.q_heads import QHeads, QHeadsConfig, greedy_action


def _heads(pool="max_attn", d=8, c=16):
    torch.manual_seed(0)
    return QHeads(QHeadsConfig(in_channels=c, grid_size=d, lang_dim=12, hidden=32, trans_hidden=8, pool=pool))


@pytest.mark.parametrize("pool", ["max_attn", "max"])
def test_shapes_and_gradients(pool):
    heads = _heads(pool)
    field = torch.randn(3, 16, 8, 8, 8, requires_grad=True)
    lang, proprio = torch.randn(3, 12, requires_grad=True), torch.randn(3, 4)
    q_trans, q_rot, q_open, q_collide = heads(field, lang, proprio)
    assert q_trans.shape == (3, 8, 8, 8) and q_rot.shape == (3, 3, 72)
    assert q_open.shape == (3, 2) and q_collide.shape == (3, 2)
    (q_trans.logsumexp((1, 2, 3)).sum() + q_rot.sum() + q_open.sum() + q_collide.sum()).backward()
    assert field.grad.abs().sum() > 0 and lang.grad.abs().sum() > 0
    for name, p in heads.named_parameters():
        if name.startswith("film.0."):
            # Behind the zero-initialized FiLM output layer: no gradient until that layer moves.
            continue
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert heads.film[-1].weight.grad.abs().sum() > 0


def test_language_conditions_translation():
    heads = _heads()
    field = torch.randn(1, 16, 8, 8, 8).expand(2, -1, -1, -1, -1)
    lang = torch.randn(2, 12)
    q0 = heads(field, lang, torch.zeros(2, 4))[0]
    torch.testing.assert_close(q0[0], q0[1])  # FiLM starts as the identity
    with torch.no_grad():
        heads.film[-1].weight.normal_(0, 0.1)  # as after some training
    q1 = heads(field, lang, torch.zeros(2, 4))[0]
    assert (q1[0] - q1[1]).abs().max() > 1e-3


@pytest.mark.slow  # ~7 s on 2 CPU cores (the 3x3x3 conv over 100^3 voxels at 128 -> 64 channels)
def test_paper_size_forward():
    heads = QHeads(QHeadsConfig(in_channels=128, grid_size=100, lang_dim=512)).eval()
    with torch.no_grad():
        q_trans, q_rot, _, _ = heads(torch.randn(1, 128, 100, 100, 100), torch.randn(1, 512), torch.randn(1, 4))
    assert q_trans.shape == (1, 100, 100, 100) and q_rot.shape == (1, 3, 72)


def test_greedy_action_and_geometry_round_trip():
    d = 100
    rng = np.random.default_rng(0)
    idx = rng.integers(0, d, size=(4, 3))
    # Pitch (y) bins away from +-90 degrees, where Euler angles are not unique.
    rot = np.stack([rng.integers(0, 72, 4), rng.integers(20, 53, 4), rng.integers(0, 72, 4)], -1)
    q_trans = torch.randn(4, d, d, d) * 0.1
    q_rot = torch.randn(4, 3, 72) * 0.1
    for b in range(4):
        q_trans[b, idx[b, 0], idx[b, 1], idx[b, 2]] = 5.0
        q_rot[b, torch.arange(3), torch.as_tensor(rot[b])] = 5.0
    q_open = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.2, 0.3], [3.0, -1.0]])
    q_collide = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.5, 0.4]])
    voxel, bins, open_, collide = greedy_action(q_trans, q_rot, q_open, q_collide)
    np.testing.assert_array_equal(voxel.numpy(), idx)
    np.testing.assert_array_equal(bins.numpy(), rot)
    assert open_.tolist() == [1, 0, 1, 0] and collide.tolist() == [0, 1, 1, 0]
    assert voxel.dtype == torch.int64 and bins.dtype == torch.int64
    # voxel index -> world point -> voxel index, and bins -> quaternion -> bins (PerAct conventions)
    points = voxel_index_to_point(voxel.numpy(), SCENE_BOUNDS, d)
    np.testing.assert_array_equal(point_to_voxel_index(points, SCENE_BOUNDS, d), idx)
    np.testing.assert_array_equal(quat_to_discrete_euler(discrete_euler_to_quat(bins)), rot)


def test_greedy_action_non_cubic_unravel():
    q = torch.zeros(1, 3, 4, 5)
    q[0, 2, 1, 3] = 1.0
    voxel, *_ = greedy_action(q, torch.zeros(1, 3, 72), torch.zeros(1, 2), torch.zeros(1, 2))
    assert voxel.tolist() == [[2, 1, 3]]


def test_bad_inputs():
    heads = _heads()
    with pytest.raises(ValueError, match="field must be"):
        heads(torch.zeros(1, 16, 8, 8, 7), torch.zeros(1, 12), torch.zeros(1, 4))
    with pytest.raises(ValueError, match="lang must be"):
        heads(torch.zeros(1, 16, 8, 8, 8), torch.zeros(1, 11), torch.zeros(1, 4))
    with pytest.raises(ValueError, match="proprio must be"):
        heads(torch.zeros(1, 16, 8, 8, 8), torch.zeros(1, 12), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="pool"):
        QHeadsConfig(pool="mean")


def test_attention_pooling_reads_features_where_translation_looks():
    heads = _heads("max_attn", d=6, c=8)
    field = torch.zeros(1, 8, 6, 6, 6)
    with torch.no_grad():  # make q_trans peak at one voxel whatever the features
        heads.trans[-1].bias.zero_()
        heads.trans[-1].weight.zero_()
    lang, proprio = torch.zeros(1, 12), torch.zeros(1, 4)
    base = heads(field, lang, proprio)[1]
    # With a flat q_trans the attention pool is the mean; a feature spike changes it (and the rotation).
    spiked = field.clone()
    spiked[0, :, 1, 2, 3] = 10.0
    assert (heads(spiked, lang, proprio)[1] - base).abs().max() > 1e-4
    # The rotation loss does not reach the translation head through the attention weights.
    heads.zero_grad()
    heads(torch.randn(1, 8, 6, 6, 6), lang, proprio)[1].sum().backward()
    assert heads.trans[-1].weight.grad is None or heads.trans[-1].weight.grad.abs().sum() == 0
