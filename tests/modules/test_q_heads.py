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
from nsactor.modules.q_heads import (
    QHeads,
    QHeadsConfig,
    decode_translation,
    flat_to_index,
    global_max_pool,
    greedy_action,
    index_to_flat,
    local_features,
)


def _heads(pool="local", levels=(8, 6), c=16, **kw):
    torch.manual_seed(0)
    return QHeads(QHeadsConfig(in_channels=c, grid_sizes=levels, lang_dim=12, hidden=32, trans_hidden=8, pool=pool,
                               **kw))


def _fields(levels=(8, 6), c=16, b=3, grad=False):
    return [torch.randn(b, c, d, d, d, requires_grad=grad) for d in levels]


@pytest.mark.parametrize("pool", ["local", "max"])
def test_shapes_and_gradients(pool):
    heads = _heads(pool)
    fields = _fields(grad=True)
    lang, proprio = torch.randn(3, 12, requires_grad=True), torch.randn(3, 4)
    q_coarse, q_fine = heads.translation(0, fields[0]), heads.translation(1, fields[1])
    assert q_coarse.shape == (3, 8, 8, 8) and q_fine.shape == (3, 6, 6, 6)
    index = q_fine.reshape(3, -1).argmax(-1)
    q_rot, q_open, q_collide = heads.actions(fields, index, lang, proprio)
    assert q_rot.shape == (3, 3, 72) and q_open.shape == (3, 2) and q_collide.shape == (3, 2)
    (q_coarse.logsumexp((1, 2, 3)).sum() + q_fine.logsumexp((1, 2, 3)).sum() + q_rot.sum() + q_open.sum()
     + q_collide.sum()).backward()
    assert all(f.grad.abs().sum() > 0 for f in fields) and lang.grad.abs().sum() > 0
    for name, p in heads.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_local_features_mean_of_the_neighbourhood_inside_the_grid():
    field = torch.arange(2 * 1 * 4 * 4 * 4, dtype=torch.float32).reshape(2, 1, 4, 4, 4)
    index = torch.tensor([index_to_flat(torch.tensor([1, 2, 1]), 4), index_to_flat(torch.tensor([0, 0, 0]), 4)])
    out = local_features(field, index)
    np.testing.assert_allclose(out[0, 0].item(), field[0, 0, 0:3, 1:4, 0:3].mean().item(), rtol=1e-6)
    # at a corner only the 8 neighbours inside the grid count
    np.testing.assert_allclose(out[1, 0].item(), field[1, 0, 0:2, 0:2, 0:2].mean().item(), rtol=1e-6)
    assert flat_to_index(index, 4).tolist() == [[1, 2, 1], [0, 0, 0]]


def test_local_pool_reads_features_where_the_chosen_voxel_is():
    heads = _heads("local", levels=(6,), c=8)
    field = torch.zeros(1, 8, 6, 6, 6)
    lang, proprio = torch.zeros(1, 12), torch.zeros(1, 4)
    here, there = index_to_flat(torch.tensor([[1, 2, 3]]), 6), index_to_flat(torch.tensor([[4, 4, 4]]), 6)
    spiked = field.clone()
    spiked[0, :, 1, 2, 3] = 10.0
    base_there = heads.actions([field], there, lang, proprio)[0]
    # a spike far from the chosen voxel changes only the global max; near it, the local features too
    d_far = (heads.actions([spiked], there, lang, proprio)[0] - base_there).abs().max()
    d_near = (heads.actions([spiked], here, lang, proprio)[0] - heads.actions([field], here, lang, proprio)[0])
    assert d_near.abs().max() > 1e-4 and not torch.allclose(d_near.abs().max(), d_far)


def test_current_rotation_copy_gain():
    heads = _heads("local", levels=(6,), c=8, current_rotation=True)
    field, lang, proprio = torch.randn(2, 8, 6, 6, 6), torch.randn(2, 12), torch.randn(2, 4)
    current = torch.tensor([[1, 2, 3], [70, 0, 36]])
    with torch.no_grad():
        heads.copy_gain.fill_(100.0)  # as after learning that most keyframes keep their orientation
    q_rot = heads.actions([field], torch.zeros(2, dtype=torch.long), lang, proprio, current_bins_B3=current)[0]
    assert q_rot.argmax(-1).tolist() == current.tolist()
    with pytest.raises(ValueError, match="current_bins must be"):
        heads.actions([field], torch.zeros(2, dtype=torch.long), lang, proprio)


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


def test_translation_decode_argmax_is_the_voxel_centre_and_local_mean_reads_between_voxels():
    d = 8
    box = torch.tensor([[0.0, 0.0, 0.0, 0.16, 0.16, 0.16]]).repeat(3, 1)  # 2 cm voxels
    q = torch.full((3, d, d, d), -30.0)
    q[0, 2, 3, 4] = 5.0  # one peak
    q[1, 2, 3, 4] = q[1, 2, 3, 5] = 5.0  # two equal neighbours along z: the label between them
    q[2, 2, 3, 4] = 5.0  # a peak, a neighbour below it at a third of its weight, and a second mode far away
    q[2, 2, 3, 3] = 5.0 - np.log(3.0)
    q[2, 7, 7, 7] = 4.9
    centre = torch.tensor([2.5, 3.5, 4.5]) * 0.02
    for b in range(3):
        torch.testing.assert_close(decode_translation(q[b:b + 1], box[b:b + 1], "argmax")[0], centre)
    mean = decode_translation(q, box, "local_mean")
    torch.testing.assert_close(mean[0], centre, atol=1e-6, rtol=0)
    torch.testing.assert_close(mean[1], centre + torch.tensor([0.0, 0.0, 0.01]), atol=1e-6, rtol=0)
    # weights 3 : 1 between z index 4 and 3 (the far peak is outside the window): z = 4.5 - 0.25 voxels
    torch.testing.assert_close(mean[2], centre - torch.tensor([0.0, 0.0, 0.005]), atol=1e-6, rtol=0)


def test_translation_decode_local_mean_ignores_cells_outside_the_grid():
    d = 4
    box = torch.tensor([[-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]])
    q = torch.zeros(1, d, d, d)  # flat: every cell of the window weighs the same
    q[0, 0, 0, 0] = 1e-3  # the argmax at a corner: only the 2x2x2 cells inside the grid count
    pos = decode_translation(q, box, "local_mean")
    # the mean of indices {0, 1} per axis is ~0.5, not 0 (which clamped copies of the corner would give)
    torch.testing.assert_close(pos[0], torch.full((3,), -1.0 + 1.0 * 0.5), atol=1e-3, rtol=0)


def test_bad_inputs():
    heads = _heads()
    good = _fields(b=1)
    with pytest.raises(ValueError, match="level 1 field must be"):
        heads.translation(1, torch.zeros(1, 16, 6, 6, 5))
    with pytest.raises(ValueError, match="expected 2 level fields"):
        heads.actions(good[:1], torch.zeros(1, dtype=torch.long), torch.zeros(1, 12), torch.zeros(1, 4))
    with pytest.raises(ValueError, match="lang must be"):
        heads.actions(good, torch.zeros(1, dtype=torch.long), torch.zeros(1, 11), torch.zeros(1, 4))
    with pytest.raises(ValueError, match="proprio must be"):
        heads.actions(good, torch.zeros(1, dtype=torch.long), torch.zeros(1, 12), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="pool"):
        QHeadsConfig(pool="mean")
    with pytest.raises(ValueError, match="translation decode must be one of .*'median'"):
        decode_translation(torch.zeros(1, 4, 4, 4), torch.zeros(1, 6), "median")
    with pytest.raises(ValueError, match=r"expected q \[B, D, D, D\]"):
        decode_translation(torch.zeros(1, 4, 4, 5), torch.zeros(1, 6))
    with pytest.raises(ValueError, match="grid_sizes"):
        QHeadsConfig(grid_sizes=(1,))


def test_one_channel_conv_equals_the_convolution_it_replaces():
    """The translation head's 3x3x3 conv to one channel (a matmul and 27 shifted sums, faster on the CPU) computes
    F.conv3d's output and gradients within float rounding."""
    import torch.nn.functional as F
    from nsactor.modules.q_heads import conv3d_to_one_channel

    torch.manual_seed(0)
    x = torch.randn(3, 5, 6, 7, 4).contiguous(memory_format=torch.channels_last_3d).requires_grad_()
    w = torch.randn(1, 5, 3, 3, 3, requires_grad=True)
    b = torch.randn(1, requires_grad=True)
    ref = F.conv3d(x, w, b, padding=1)[:, 0]
    out = conv3d_to_one_channel(x, w, b)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    g = torch.randn_like(ref)
    for a, c in zip(torch.autograd.grad(ref, (x, w, b), g), torch.autograd.grad(out, (x, w, b), g), strict=True):
        torch.testing.assert_close(c, a, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("channels_last", [False, True])
def test_global_max_pool_equals_amax_with_its_gradient(channels_last):
    torch.manual_seed(0)
    x = torch.randn(3, 5, 4, 6, 7)  # no ties: the gradient is the same one-hot as amax's
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    g = torch.randn(3, 5)
    out = global_max_pool(a)
    assert torch.equal(out, b.amax(dim=(2, 3, 4)))
    out.backward(g)
    b.amax(dim=(2, 3, 4)).backward(g)
    assert torch.equal(a.grad, b.grad)
    # with ties the whole gradient goes to one of the tied voxels (amax splits it); the sum per channel is the same
    t = torch.zeros(2, 3, 4, 4, 4, requires_grad=True)
    global_max_pool(t).sum().backward()
    assert torch.equal(t.grad.flatten(2).sum(-1), torch.ones(2, 3))
    assert int((t.grad != 0).sum()) == 2 * 3
