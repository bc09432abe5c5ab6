import numpy as np
import pytest
import torch
from nsactor.envs.geometry import SCENE_BOUNDS, point_to_voxel_index, voxel_index_to_point
from nsactor.modules.voxelizer import (
    INDEX_CHANNELS,
    OCCUPANCY_CHANNEL,
    RGB_CHANNELS,
    XYZ_CHANNELS,
    Voxelizer,
    VoxelizerConfig,
)

D = 10  # 10 cm voxels in a 1 m box
# Exactly representable in float32, so a point "on the max bound" really is on it (SCENE_BOUNDS' 1.6 in
# float32 is 1.60000002, just outside).
BOX = (-0.5, -0.5, 0.5, 0.5, 0.5, 1.5)


def _centre(ix, iy, iz):
    return voxel_index_to_point(np.array([ix, iy, iz]), BOX, D)


def test_hand_built_points():
    vox = Voxelizer(VoxelizerConfig(grid_size=D, bounds=BOX))
    c = _centre(1, 2, 3)
    pts = [
        c + [0.01, 0.0, 0.0],  # voxel (1,2,3)
        c + [-0.03, 0.02, 0.04],  # voxel (1,2,3): averaged with the first
        _centre(7, 0, 9),  # voxel (7,0,9)
        BOX[3:],  # exactly on the max corner -> clipped into (9,9,9) like point_to_voxel_index
        [BOX[0] - 0.01, 0.0, 1.0],  # outside in x -> dropped
        _centre(5, 5, 5),  # inside but marked invalid -> dropped
        [float("nan"), 0.0, 1.0],  # non-finite -> dropped
    ]
    cols = [
        [1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.2, 0.4, 0.6],
        [1.0, 1.0, 1.0],
        [1, 1, 1],
        [1, 1, 1],
        [1, 1, 1],
    ]
    points = torch.tensor(np.array(pts), dtype=torch.float32)[None]
    colors = torch.tensor(cols, dtype=torch.float32)[None]
    valid = torch.ones(1, len(pts), dtype=torch.bool)
    valid[0, 5] = False
    out = vox(points, colors, valid)[0]

    assert out.shape == (10, D, D, D)
    occ = out[OCCUPANCY_CHANNEL]
    assert set(map(tuple, occ.nonzero().tolist())) == {(1, 2, 3), (7, 0, 9), (9, 9, 9)}
    assert torch.all((occ == 0) | (occ == 1))
    mean_xyz = (points[0, 0] + points[0, 1]) / 2
    torch.testing.assert_close(out[XYZ_CHANNELS, 1, 2, 3], mean_xyz)
    torch.testing.assert_close(out[RGB_CHANNELS, 1, 2, 3], torch.tensor([0.5, 0.0, 0.5]))
    torch.testing.assert_close(out[RGB_CHANNELS, 7, 0, 9], torch.tensor([0.2, 0.4, 0.6]))
    torch.testing.assert_close(out[XYZ_CHANNELS, 9, 9, 9], torch.tensor(BOX[3:]))
    # Empty voxels carry zeros in the data channels; the index grid is everywhere.
    assert out[:7, 5, 5, 5].abs().sum() == 0
    torch.testing.assert_close(out[INDEX_CHANNELS, 1, 2, 3], torch.tensor([1, 2, 3]) / (D - 1))
    torch.testing.assert_close(out[INDEX_CHANNELS, 9, 0, 4], torch.tensor([9, 0, 4]) / (D - 1))


def test_batch_items_are_independent():
    vox = Voxelizer(VoxelizerConfig(grid_size=D, bounds=BOX))
    p = torch.tensor(np.array([_centre(0, 0, 0), _centre(3, 4, 5)]), dtype=torch.float32)
    out = vox(p[:, None], torch.ones(2, 1, 3))
    assert out[0, OCCUPANCY_CHANNEL].sum() == 1 and out[0, OCCUPANCY_CHANNEL, 0, 0, 0] == 1
    assert out[1, OCCUPANCY_CHANNEL].sum() == 1 and out[1, OCCUPANCY_CHANNEL, 3, 4, 5] == 1


@pytest.mark.parametrize("grid_size", [48, 100])
def test_voxel_index_matches_geometry_labels(grid_size):
    # Labels come from geometry.point_to_voxel_index: every in-bounds point must land in that voxel,
    # including points a hair away from voxel boundaries.
    rng = np.random.default_rng(0)
    b = np.array(SCENE_BOUNDS)
    res = (b[3:] - b[:3]) / grid_size
    idx = rng.integers(0, grid_size, size=(2000, 3))
    on_edges = b[:3] + idx * res + rng.choice([-1e-7, 0.0, 1e-7], size=(2000, 3))
    uniform = rng.uniform(b[:3], b[3:], size=(2000, 3))
    pts = np.clip(np.concatenate([on_edges, uniform]), b[:3], b[3:]).astype(np.float32)
    vox = Voxelizer(VoxelizerConfig(grid_size=grid_size))
    got = vox.voxel_indices(torch.from_numpy(pts)[None])[0].numpy()
    np.testing.assert_array_equal(got, point_to_voxel_index(pts, SCENE_BOUNDS, grid_size))

    out = vox(torch.from_numpy(pts[:50])[None], torch.zeros(1, 50, 3))
    want = {tuple(i) for i in point_to_voxel_index(pts[:50], SCENE_BOUNDS, grid_size)}
    assert set(map(tuple, out[0, OCCUPANCY_CHANNEL].nonzero().tolist())) == want


def test_bad_inputs():
    vox = Voxelizer(VoxelizerConfig(grid_size=D))
    with pytest.raises(ValueError, match=r"\[B, N, 3\]"):
        vox(torch.zeros(5, 3), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="colors"):
        vox(torch.zeros(1, 5, 3), torch.zeros(1, 4, 3))
    with pytest.raises(ValueError, match="valid"):
        vox(torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), torch.ones(1, 5))
    with pytest.raises(TypeError):
        vox(torch.zeros(1, 5, 3, dtype=torch.long), torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="grid_size"):
        VoxelizerConfig(grid_size=1)
    with pytest.raises(ValueError, match="min < max"):
        VoxelizerConfig(bounds=(0, 0, 0, 1, -1, 1))


@pytest.mark.parametrize("features", ["local", "peract"])
def test_saturation_colour_tints_a_voxel_with_a_small_coloured_part(features):
    """colour="saturation": a voxel of one colour (grey or coloured) and every non-colour channel read exactly as under
    the mean; one red point among nine grey ones tints its voxel far more than the mean does."""
    mean = Voxelizer(VoxelizerConfig(grid_size=D, bounds=BOX, features=features))
    sat = Voxelizer(VoxelizerConfig(grid_size=D, bounds=BOX, features=features, colour="saturation"))
    a, b = _centre(1, 2, 3), _centre(6, 6, 6)
    offsets = np.linspace(-0.04, 0.04, 10)[:, None] * np.array([1.0, 0.5, -0.7])
    pts = np.concatenate([a + offsets, b + offsets, [_centre(8, 1, 1)] * 3])
    grey, red = [0.72, 0.74, 0.78], [0.85, 0.12, 0.10]
    cols = np.array([grey] * 9 + [red] + [red] * 10 + [[0.2, 0.9, 0.3], [0.2, 0.9, 0.3], [0.6, 0.6, 0.6]])
    p = torch.tensor(pts, dtype=torch.float32)[None]
    c = torch.tensor(cols, dtype=torch.float32)[None]
    vm, vs = mean(p, c)[0], sat(p, c)[0]
    keep = [i for i in range(10) if i not in range(RGB_CHANNELS.start, RGB_CHANNELS.stop)]
    torch.testing.assert_close(vs[keep], vm[keep])  # positions, occupancy, index untouched
    torch.testing.assert_close(vs[RGB_CHANNELS, 6, 6, 6], vm[RGB_CHANNELS, 6, 6, 6])  # all red: the same red
    empty = vm[OCCUPANCY_CHANNEL] == 0
    assert bool((vs[RGB_CHANNELS][:, empty] == 0).all())
    to01 = (lambda x: (x + 1) / 2) if features == "local" else (lambda x: x)
    r_mean, r_sat = to01(vm[RGB_CHANNELS, 1, 2, 3]), to01(vs[RGB_CHANNELS, 1, 2, 3])
    # the mean: red - blue 0.1 * 0.75 - 0.9 * 0.06 = 0.021; weighted, the red point weighs 0.78 against 9 x 0.11
    assert float(r_mean[0] - r_mean[2]) < 0.03
    w_red, w_grey = 0.75 + 0.05, 0.06 + 0.05
    expect = (w_red * torch.tensor(red) + 9 * w_grey * torch.tensor(grey)) / (w_red + 9 * w_grey)
    torch.testing.assert_close(r_sat, expect, atol=1e-5, rtol=1e-5)
    assert float(r_sat[0] - r_sat[2]) > 0.25  # 0.30: the cap tints the voxel


def test_bad_colour_settings():
    with pytest.raises(ValueError, match="colour must be one of"):
        VoxelizerConfig(colour="max")
    with pytest.raises(ValueError, match="saturation_floor must be > 0"):
        VoxelizerConfig(colour="saturation", saturation_floor=0.0)
