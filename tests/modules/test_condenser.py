import pytest
import torch
from nsactor.modules.condenser import CondenserConfig, DimensionCondenser, DimensionExpander


def test_paper_sizes():
    cfg = CondenserConfig(in_channels=128, grid_size=100, map_size=256)
    cond, exp = DimensionCondenser(cfg).eval(), DimensionExpander(cfg).eval()
    with torch.no_grad():
        m = cond(torch.randn(1, 128, 100, 100, 100))
        assert m.shape == (1, 3, 256, 256)
        assert m.abs().max() <= 1.0
        v_ns = exp(m)
    assert v_ns.shape == (1, 128, 100, 100, 100)
    assert v_ns.abs().max() == 0  # zero-initialized output: v + v_ns == v at init


@pytest.mark.parametrize("d,m", [(48, 64), (64, 64), (48, 32)])
def test_cpu_sizes_and_gradients(d, m):
    cfg = CondenserConfig(in_channels=32, grid_size=d, map_size=m, hidden_channels=32, zero_init_expander=False)
    cond, exp = DimensionCondenser(cfg), DimensionExpander(cfg)
    v = torch.randn(2, 32, d, d, d, requires_grad=True)
    map_ = cond(v)
    assert map_.shape == (2, 3, m, m)
    out = exp(map_)
    assert out.shape == v.shape
    out.square().mean().backward()
    assert v.grad.abs().sum() > 0
    for name, p in [*cond.named_parameters(), *exp.named_parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_zero_init_expander_still_learns():
    # The zero conv passes gradient to its own weights at step 0, so the branch can switch on.
    cfg = CondenserConfig(in_channels=4, grid_size=8, map_size=16, hidden_channels=8)
    exp = DimensionExpander(cfg)
    exp(torch.rand(1, 3, 16, 16) * 2 - 1).sum().backward()
    assert exp.expand.weight.grad.abs().sum() > 0


def test_height_is_folded_not_pooled():
    # Two volumes that differ only in the height (z) at which a feature sits give different maps.
    torch.manual_seed(0)
    cfg = CondenserConfig(in_channels=2, grid_size=6, map_size=6, hidden_channels=8)
    cond = DimensionCondenser(cfg)
    a, b = torch.zeros(1, 2, 6, 6, 6), torch.zeros(1, 2, 6, 6, 6)
    a[0, 0, 2, 3, 1] = 5.0
    b[0, 0, 2, 3, 4] = 5.0
    assert (cond(a) - cond(b)).abs().max() > 1e-4


def test_bad_shapes_and_config():
    cfg = CondenserConfig(in_channels=4, grid_size=8, map_size=16, hidden_channels=8)
    with pytest.raises(ValueError, match=r"\[B, 4, 8, 8, 8\]"):
        DimensionCondenser(cfg)(torch.zeros(1, 4, 8, 8, 7))
    with pytest.raises(ValueError, match=r"\[B, 3, 16, 16\]"):
        DimensionExpander(cfg)(torch.zeros(1, 3, 8, 8))
    with pytest.raises(ValueError, match="norm_groups"):
        CondenserConfig(hidden_channels=30, norm_groups=8)
    with pytest.raises(ValueError, match="map_size"):
        CondenserConfig(map_size=0)


def test_birds_eye_view_keeps_every_column_on_a_coarser_map():
    from nsactor.modules.condenser import birds_eye_view
    from nsactor.modules.voxelizer import OCCUPANCY_CHANNEL, RGB_CHANNELS

    vox = torch.zeros(1, 10, 16, 16, 16)
    vox[:, OCCUPANCY_CHANNEL, 3, 5, 2] = 1.0  # one occupied voxel, in an odd column that subsampling would skip
    vox[:, RGB_CHANNELS, 3, 5, 2] = 0.5
    full = birds_eye_view(vox, 16, features="local")
    assert full[0, :, 3, 5].tolist() == [0.5] * 3 and (full[0, :, 0, 0] == -1).all()
    half = birds_eye_view(vox, 8, features="local")
    assert half.shape == (1, 3, 8, 8)
    # the 2x2 block of cell (1, 2) holds the voxel's column and three empty ones
    assert torch.allclose(half[0, :, 1, 2], torch.full((3,), (0.5 - 3.0) / 4))
    assert (half[0, :, 0, 0] == -1).all()
    double = birds_eye_view(vox, 32, features="local")
    assert (double[0, :, 6:8, 10:12] == 0.5).all()
