"""NSactor actor/loss contracts, gradient paths, KV-cache equivalence, greedy round trip and an overfit check."""

import pytest
import torch
from nsactor.agents import keys as A
from nsactor.agents.nsactor import (
    LOSS_KEYS,
    CascadeHeads,
    GreedyAction,
    NSactorConfig,
    NSactorEncoder,
    NSactorLoss,
    make_actor,
    make_loss,
    make_optimizer,
    translation_index,
    voxel_of,
)
from nsactor.envs import keys as K
from nsactor.envs import make_env
from nsactor.envs.data import CollectionConfig, collect_demos, load_demos
from nsactor.envs.geometry import quat_to_discrete_euler
from nsactor.envs.keys import ROT_BINS
from nsactor.modules.q_heads import flat_to_index
from nsactor.modules.teachers import MiniLMLanguageEncoder, SemanticLabelTeacher
from tensordict import TensorDict
from torchrl.collectors import Collector

TASKS = ["phone_on_base", "slide_block_to_color_target"]


@pytest.fixture(scope="module")
def encoder():
    return MiniLMLanguageEncoder()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect_demos(CollectionConfig(tasks=TASKS, demos_per_task=2, out=str(out), workers=1, seed=0, image_size=64,
                                   nerf_views=2, nerf_image_size=16, progress=False))
    return out


def _batch(demos, encoder, n=4, seed=0, keyframes_only=True):
    ds = load_demos(demos, batch_size=n, seed=seed, keyframes_only=keyframes_only)
    return ds.sample(), ds


def _agent(encoder, ds, **overrides):
    torch.manual_seed(0)
    cfg = NSactorConfig.cpu(**overrides)
    actor = make_actor(cfg, encoder)
    return cfg, actor, make_loss(actor, SemanticLabelTeacher(ds.semantic_labels, encoder))


def test_loss_returns_named_losses_and_does_not_mutate_its_input(demos, encoder):
    batch, ds = _batch(demos, encoder)
    _, actor, _ = _agent(encoder, ds)
    # the cpu preset has the rendering loss off; GNFactor's weight turns it on
    loss = make_loss(actor, SemanticLabelTeacher(ds.semantic_labels, encoder), lambda_recon=0.01)
    before = batch.clone()
    out = loss(batch)
    assert set(LOSS_KEYS) <= set(out.keys())
    for k in LOSS_KEYS:
        assert out[k].ndim == 0 and torch.isfinite(out[k])
    assert float(out[A.LOSS_RECON]) > 0 and float(out[A.LOSS_TOKEN]) > 0
    assert set(batch.keys(True, True)) == set(before.keys(True, True))
    for k in before.keys(True, True):
        assert torch.equal(batch[k], before[k]), k


def test_action_loss_alone_reaches_transformer_encoder_and_heads(demos, encoder):
    batch, ds = _batch(demos, encoder)
    _, actor, loss = _agent(encoder, ds)
    out = loss(batch)
    action = out[A.LOSS_TRANS] + out[A.LOSS_ROT] + out[A.LOSS_OPEN] + out[A.LOSS_COLLIDE]
    action.backward()
    enc, ref, heads = actor.encoder.module, actor.refiner.module, actor.heads.module

    def grad_norm(m):
        return sum(float(p.grad.abs().sum()) for p in m.parameters() if p.grad is not None)

    # the expander starts at zero (v_ns = 0), so the transformer gets its first gradient through it once the
    # expander's output weights are non-zero; check both facts
    assert grad_norm(enc.unet) > 0 and grad_norm(heads.q_heads) > 0 and grad_norm(ref.expander) > 0
    assert grad_norm(heads.fine_encoder) > 0
    # likewise the FiLM layers start at zero (unconditioned encoders): the condition MLP gets gradients through them
    # once they are non-zero
    for p in actor.parameters():
        p.grad = None
    with torch.no_grad():
        ref.expander.expand.weight.normal_(0, 0.1)
        enc.unet.film.weight.normal_(0, 0.01)
    out = loss(batch)
    (out[A.LOSS_TRANS] + out[A.LOSS_ROT] + out[A.LOSS_OPEN] + out[A.LOSS_COLLIDE]).backward()
    assert grad_norm(ref.transformer) > 0 and grad_norm(enc.cond) > 0
    assert grad_norm(ref.condenser) > 0  # through the straight-through teacher input
    assert all(p.grad is None for p in ref.tokenizer.parameters())  # frozen


def _voxels(actor, batch):
    td = actor.prepare(batch.copy())
    return td, actor.encoder.module.voxelizer(td[A.POINT_CLOUD], td[A.POINT_COLORS])


def test_observation_drives_the_next_scale_branch(demos, encoder):
    batch, ds = _batch(demos, encoder, n=2)
    _, actor, _ = _agent(encoder, ds)
    unet, ref = actor.encoder.module.unet, actor.refiner.module
    with torch.no_grad():
        ref.expander.expand.weight.normal_(0, 0.1)
        td, vox = _voxels(actor, batch)
        cond = torch.zeros(2, actor.cfg.cond_dim)
        vns_a = ref(unet(vox, cond), vox, td[A.LANG_EMBEDDING])[1]
        vox_b = vox.flip(2)  # a different observation (mirrored scene)
        vns_b = ref(unet(vox_b, cond), vox_b, td[A.LANG_EMBEDDING])[1]
    assert (vns_a - vns_b).abs().max() > 1e-4


def test_kv_cached_inference_equals_teacher_forced(demos, encoder):
    batch, ds = _batch(demos, encoder, n=2)
    _, actor, _ = _agent(encoder, ds)
    actor.eval()
    ref = actor.refiner.module
    with torch.no_grad():
        ref.expander.expand.weight.normal_(0, 0.1)
        ref.use_kv_cache = False
        a = actor.q_network(batch.copy())
        ref.use_kv_cache = True
        b = actor.q_network(batch.copy())
    keys = [A.TOKEN_LOGITS, A.ACTION_FIELD, A.Q_TRANS, A.Q_TRANS_FINE, A.Q_ROT, A.Q_OPEN, A.Q_COLLIDE]
    for key in keys:
        assert (a[key] - b[key]).abs().max() <= 1e-4, key
    # the cpu preset infers in one masked pass (faster at 85 tokens), the paper preset with the cache; both overridable
    assert _agent(encoder, ds)[1].refiner.module.use_kv_cache is False and NSactorConfig.paper().kv_cache
    assert make_actor(NSactorConfig.cpu(), encoder, cached_inference=True).refiner.module.use_kv_cache is True


def test_greedy_action_round_trips_the_labels(demos, encoder):
    """One-hot Q volumes at the label voxels (coarse and fine) give back the label action to within a fine voxel."""
    batch, ds = _batch(demos, encoder, n=8)
    cfg = NSactorConfig.cpu()
    D, d, h = cfg.grid_size, cfg.fine.grid_size, cfg.fine.half_size
    pos = batch[K.ACTION, K.POSITION]
    coarse = translation_index(pos, cfg.bounds, D)
    box = torch.cat([pos - h + 0.003, pos + h + 0.003], -1)  # the label sits off-centre in its cube
    fine = voxel_of(pos, box, d)
    q = TensorDict({
        A.Q_TRANS: torch.nn.functional.one_hot(coarse, D**3).float().reshape(-1, D, D, D),
        A.Q_TRANS_FINE: torch.nn.functional.one_hot(fine, d**3).float().reshape(-1, d, d, d),
        A.FINE_BOX: box,
        A.Q_ROT: torch.nn.functional.one_hot(batch[K.ACTION, ROT_BINS], 72).float(),
        A.Q_OPEN: torch.nn.functional.one_hot(batch[K.ACTION, K.GRIPPER_OPEN].reshape(-1), 2).float(),
        A.Q_COLLIDE: torch.nn.functional.one_hot(batch[K.ACTION, K.IGNORE_COLLISIONS].reshape(-1), 2).float(),
    }, batch_size=[8])
    act = GreedyAction(cfg)(q)[K.ACTION]
    half_voxel = h / d
    assert (act[K.POSITION] - pos).abs().max() <= half_voxel + 1e-6
    assert torch.equal(torch.from_numpy(quat_to_discrete_euler(act[K.QUATERNION].numpy())), batch[K.ACTION, ROT_BINS])
    assert torch.equal(act[K.GRIPPER_OPEN], batch[K.ACTION, K.GRIPPER_OPEN])
    assert torch.equal(act[K.IGNORE_COLLISIONS], batch[K.ACTION, K.IGNORE_COLLISIONS])


def test_local_mean_decoding_reads_the_label_between_voxel_centres(demos, encoder):
    """A fine Q volume peaked smoothly at the label (off the voxel centres): ``local_mean`` lands nearer the label than
    the best voxel's centre; the field validates, round-trips through the checkpoint dict and defaults to argmax."""
    batch, _ = _batch(demos, encoder, n=8)
    cfg = NSactorConfig.cpu(translation_decode="local_mean")
    assert NSactorConfig.from_dict(cfg.to_dict()).translation_decode == "local_mean"
    legacy = cfg.to_dict()
    del legacy["translation_decode"]  # a checkpoint saved before the field existed decodes as it was evaluated
    assert NSactorConfig.from_dict(legacy).translation_decode == "argmax"
    with pytest.raises(ValueError, match="translation_decode must be one of"):
        NSactorConfig.cpu(translation_decode="softargmax")
    d, h = cfg.fine.grid_size, cfg.fine.half_size
    pos = batch[K.ACTION, K.POSITION]
    box = torch.cat([pos - h + 0.0012, pos + h + 0.0012], -1)  # the label 0.44 voxels off a centre on each axis
    cell = (pos - box[:, :3]) / (2 * h) * d - 0.5  # the label in voxel units
    grid = torch.arange(d, dtype=torch.float32)
    sq = sum(((grid - cell[:, i, None]) ** 2).reshape(-1, *[d if j == i else 1 for j in range(3)]) for i in range(3))
    q = TensorDict({
        A.Q_TRANS: torch.zeros(8, cfg.grid_size, cfg.grid_size, cfg.grid_size), A.Q_TRANS_FINE: -sq / (2 * 0.6**2),
        A.FINE_BOX: box, A.Q_ROT: torch.zeros(8, 3, 72), A.Q_OPEN: torch.zeros(8, 2), A.Q_COLLIDE: torch.zeros(8, 2),
    }, batch_size=[8])
    err = {mode: (GreedyAction(NSactorConfig.cpu(translation_decode=mode))(q.clone())[K.ACTION, K.POSITION] - pos)
           .norm(dim=-1) for mode in ("argmax", "local_mean")}
    voxel = 2 * h / d
    assert (err["argmax"] > 0.7 * voxel).all()  # sqrt(3) x 0.44 = 0.76 voxels from the best voxel's centre
    assert (err["local_mean"] < 0.5 * err["argmax"]).all()


def test_fine_cube_follows_the_label_in_training_and_the_argmax_at_inference(demos, encoder):
    batch, ds = _batch(demos, encoder, n=4)
    cfg, actor, loss = _agent(encoder, ds)
    pos = batch[K.ACTION, K.POSITION]
    td = batch.copy()
    td.set(A.TARGET_POSITION, pos)
    out = actor.q_network(td)  # training mode: the cube holds the label, within the jitter of its coarse voxel
    box = out[A.FINE_BOX]
    centre = (box[:, :3] + box[:, 3:]) / 2
    coarse_half = (torch.tensor(cfg.bounds[3:]) - torch.tensor(cfg.bounds[:3])) / cfg.grid_size / 2
    assert ((centre - pos).abs() <= coarse_half + cfg.fine.jitter + 1e-5).all()
    actor.eval()
    with torch.no_grad():
        q = actor.q_network(batch.copy())  # inference: around the coarse argmax
    D = cfg.grid_size
    idx = flat_to_index(q[A.Q_TRANS].reshape(4, -1).argmax(-1), D).float()
    lo, hi = torch.tensor(cfg.bounds[:3]), torch.tensor(cfg.bounds[3:])
    expected = lo + (idx + 0.5) * (hi - lo) / D
    torch.testing.assert_close((q[A.FINE_BOX][:, :3] + q[A.FINE_BOX][:, 3:]) / 2, expected)


def test_plain_load_demos_batches_feed_the_loss_and_missing_keys_are_named(demos, encoder):
    ds = load_demos(demos, batch_size=4)
    batch = ds.sample()  # carries the instruction text: no manual language attachment needed
    _, _, loss = _agent(encoder, ds)
    out = loss(batch)
    assert torch.isfinite(out[A.LOSS_TRANS])
    with pytest.raises(KeyError, match="instruction"):
        loss(batch.exclude(K.INSTRUCTION))
    with pytest.raises(KeyError, match="rot_bins"):
        loss(batch.exclude((K.ACTION, ROT_BINS)))
    with pytest.raises(KeyError, match="depth"):
        loss(batch.exclude((K.CAMERAS, "front", K.DEPTH)))


def test_actor_runs_inside_a_torchrl_collector(encoder):
    cfg = NSactorConfig.cpu()
    actor = make_actor(cfg, encoder).eval()
    collector = Collector(lambda: make_env("phone_on_base", cameras=("front",), image_size=64, nerf_views=0), actor,
                          frames_per_batch=2, total_frames=2, auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert batches[0].batch_size[0] == 2
    assert batches[0][K.ACTION, K.POSITION].shape == (2, 3)
    q = batches[0][K.ACTION, K.QUATERNION]
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(2))


@pytest.mark.parametrize("predictor", ["var", "none"])
def test_cpu_preset_overfits_eight_transitions(demos, encoder, predictor):
    """The "it really learns" check: 100% action accuracy on 8 fixed real demo rows within 300 steps (teacher-forced
    accuracies of the loss): the coarse voxel, the rotation bins, gripper and collision exactly, the fine level within
    one 2 cm voxel (its cube is re-jittered by up to 4 cm every step, so its label voxel moves; measured: exact
    fine-voxel accuracy reaches 0.5-0.75 here)."""
    batch, ds = _batch(demos, encoder, n=8, seed=3)
    _, _, loss = _agent(encoder, ds, predictor=predictor)
    opt = make_optimizer(loss, lr=2e-2)  # LAMB's trust-ratio step; the recipes' rate (docs/experiments.md)
    hit = None
    for step in range(300):
        out = loss(batch)
        opt.zero_grad()
        NSactorLoss.total(out).backward()
        opt.step()
        accs = [float(out[k]) for k in ("acc_trans", "acc_trans_fine_1", "acc_rot", "acc_open", "acc_collide")]
        if all(a == 1.0 for a in accs):
            hit = step
            break
    assert hit is not None, f"accuracies after 300 steps: {accs}"


def test_branch_signal_measures_the_refinement_tokens_and_instruction_changes(demos, encoder):
    from nsactor.agents.diagnostics import branch_signal

    ds = load_demos(demos, keyframes_only=True)
    _, actor, loss = _agent(encoder, ds)
    with torch.no_grad():
        actor.refiner.module.expander.expand.weight.normal_(0, 0.1)  # v_ns starts at zero; give it a size
        out = loss(ds.sample(4))
    assert 0 <= float(out["acc_token"]) <= 1 and float(out["vns_ratio"]) > 0  # the training diagnostics
    res = branch_signal(actor, ds, ["put the phone on the base", "slide the block to blue target"])
    assert res["rows"] == len(ds.data) and res["vns_ratio"] > 0 and 0 <= res["token_accuracy"] <= 1
    for change in res["instruction_change"].values():
        assert change["v_ns"] >= 0 and change["v"] >= 0 and 0 <= change["trans"] <= 1
    assert actor.training  # left as it was
    with pytest.raises(ValueError, match="predictor='var'"):
        branch_signal(_agent(encoder, ds, predictor="none")[1], ds, ["x"])


def test_configs_naming_the_removed_fine_branch_level_are_refused():
    """The next-scale branch refines the coarse volume only: a checkpoint config with ``branch_level="coarse"`` (what
    every schema-3 run used) reads as today's, any other level is refused by name."""
    d = NSactorConfig.cpu().to_dict()
    assert NSactorConfig.from_dict(d | {"branch_level": "coarse"}) == NSactorConfig.cpu()
    with pytest.raises(ValueError, match="branch_level='fine'"):
        NSactorConfig.from_dict(d | {"branch_level": "fine"})


def test_hard_tokens_decode_the_argmax_codes_with_a_straight_through_gradient(demos, encoder):
    batch, ds = _batch(demos, encoder, n=2)
    _, actor, loss = _agent(encoder, ds, token_mode="hard")
    ref = actor.refiner.module
    with torch.no_grad():
        ref.expander.expand.weight.normal_(0, 0.1)
    td, vox = _voxels(actor, batch)
    v = actor.encoder.module.unet(vox, torch.zeros(2, actor.cfg.cond_dim))
    _, v_ns, logits, _ = ref(v, vox, td[A.LANG_EMBEDDING])
    q = ref.tokenizer.quantize
    indices = [i.reshape(2, pn, pn) for i, pn in zip(q.split_scales(logits.argmax(-1)), q.patch_nums, strict=True)]
    expected = ref.expander(ref.tokenizer.fhat_to_images(q.indices_to_fhat(indices), clamp=False))
    assert torch.allclose(v_ns, expected, atol=1e-5)  # exactly the argmax codes, decoded
    v_ns.square().sum().backward()
    assert ref.transformer.head.weight.grad.abs().sum() > 0  # the straight-through path reaches the transformer
    with pytest.raises(ValueError, match="token_mode"):
        NSactorConfig.cpu(token_mode="gumbel")


def test_whitened_language_separates_a_tasks_variations_and_survives_the_checkpoint(demos, encoder, tmp_path):
    from nsactor.agents.checkpoint import save_checkpoint
    from nsactor.agents.nsactor import MODEL_SCHEMA_VERSION
    from nsactor.agents.training import build_agent, load_policy, training_instructions

    ds = load_demos(demos, batch_size=2, seed=0, keyframes_only=True)
    vocab = training_instructions(ds)
    assert set(vocab) == {e.instruction for e in ds.meta.episodes} and len(vocab) == len(set(vocab))
    pair = ["turn left tap", "turn right tap"]
    E = encoder.encode(pair).float()
    prop = torch.tensor([[1.0, 0.04, 0.04, -1.0]]).expand(2, 4)

    def rel(x):
        return float((x[0] - x[1]).norm() / (0.5 * (x[0].norm() + x[1].norm())))

    sep = {}
    for norm in ("none", "whiten"):
        torch.manual_seed(0)
        cfg = NSactorConfig.cpu(lang_norm=norm)
        actor, _ = build_agent(cfg, ds.semantic_labels, instructions=vocab + pair)
        net = actor.encoder.module
        with torch.no_grad():
            lang = net.lang_norm(E) if norm == "whiten" else E
            sep[norm] = rel(net.cond(torch.cat([lang, net.proprio_enc(prop)], -1)))
    # at initialization the FiLM condition of the two taps differs several times more once whitened
    assert int(net.lang_norm.fitted_on) == len(set(vocab + pair)) and sep["whiten"] > 3 * sep["none"], sep
    with pytest.raises(ValueError, match="training instructions"):
        build_agent(NSactorConfig.cpu(lang_norm="whiten"), ds.semantic_labels)
    with pytest.raises(ValueError, match="lang_norm"):
        NSactorConfig.cpu(lang_norm="pca")
    with pytest.raises(ValueError, match="shrink must be a number >= 0, got -0.5"):
        NSactorConfig.cpu(lang_whiten_shrink=-0.5)
    path = tmp_path / "ck.pt"
    save_checkpoint(path, {"model_schema": MODEL_SCHEMA_VERSION, "model_config": cfg.to_dict(),
                           "loss_state": {"actor." + k: v for k, v in actor.state_dict().items()}})
    loaded = load_policy(path).encoder.module.lang_norm
    assert torch.equal(loaded.W_LL, net.lang_norm.W_LL) and torch.equal(loaded.mean_L, net.lang_norm.mean_L)


def test_time_octaves_feed_the_condition_and_heads_and_round_trip(demos, encoder):
    batch, ds = _batch(demos, encoder, n=2)
    cfg, actor, loss = _agent(encoder, ds)
    assert cfg.time_octaves == 4 and NSactorConfig.paper().time_octaves == 0  # the cpu preset's default
    assert cfg.heads.proprio_dim == 4 + 8 and NSactorConfig.from_dict(cfg.to_dict()) == cfg
    assert NSactorConfig.from_dict({k: v for k, v in NSactorConfig.cpu().to_dict().items()
                                    if k != "time_octaves"}).heads.proprio_dim == 4  # older checkpoints: raw time
    out = loss(batch)
    (out[A.LOSS_TRANS] + out[A.LOSS_ROT]).backward()
    # the heads read the code (the FiLM layers start at zero, so the condition gets its gradient later)
    assert torch.isfinite(out[A.LOSS_TRANS]) and actor.heads.module.q_heads.mlp[0].weight.grad[:, -8:].abs().sum() > 0
    # the FiLM condition of two consecutive keyframes (time 1 and 1 - 2/24) differs more with the code than without
    lang = torch.zeros(2, cfg.lang_dim)
    prop = torch.tensor([[0.0, 0.01, 0.01, 1.0], [0.0, 0.01, 0.01, 1.0 - 2 / 24]])

    def gap(net):
        with torch.no_grad():
            c = net.cond(torch.cat([lang, net.proprio_enc(prop)], -1))
        return float((c[0] - c[1]).norm())

    _, raw, _ = _agent(encoder, ds, time_octaves=0)
    assert gap(actor.encoder.module) > 3 * gap(raw.encoder.module)
    with pytest.raises(ValueError, match="time_octaves must be an int in"):
        NSactorConfig.cpu(time_octaves=-2)


def test_voxel_colour_reaches_both_levels_and_older_configs_read_mean():
    cfg = NSactorConfig.cpu(voxel_colour="saturation")
    coarse, fine = NSactorEncoder(cfg).voxelizer, CascadeHeads(cfg).fine_voxelizer
    assert coarse.cfg.colour == "saturation" and fine.cfg.colour == "saturation"
    assert NSactorConfig.from_dict(cfg.to_dict()).voxel_colour == "saturation"
    older = cfg.to_dict()
    del older["voxel_colour"]  # a checkpoint's config from before the option pooled colours by the mean
    assert NSactorConfig.from_dict(older).voxel_colour == "mean"
    with pytest.raises(ValueError, match="colour must be one of"):
        NSactorConfig.cpu(voxel_colour="max")


def test_fine_coarse_entry_pointwise_reads_the_coarse_channels_through_a_1x1x1_map():
    from nsactor.agents.nsactor import FineLevelConfig
    from nsactor.modules.voxelizer import NUM_VOXEL_CHANNELS

    cfg = NSactorConfig.cpu(fine=FineLevelConfig(grid_size=16, half_size=0.16, jitter=0.04, coarse_entry="pointwise"))
    fine_encoder = CascadeHeads(cfg).fine_encoder
    coarse = cfg.feature_channels + 1  # the coarse field's channels and its translation heat map
    assert fine_encoder.conv0.conv.weight.shape[1] == NUM_VOXEL_CHANNELS
    assert fine_encoder.conv0.extra.weight.shape[:2] == (cfg.unet_channels[0], coarse)
    assert NSactorEncoder(cfg).unet.conv0.extra is None  # the coarse level has no extra channels
    assert CascadeHeads(NSactorConfig.cpu()).fine_encoder.conv0.extra is None  # the default keeps the 3x3x3 entry
    assert NSactorConfig.from_dict(cfg.to_dict()).fine.coarse_entry == "pointwise"
    older = cfg.to_dict()
    del older["fine"]["coarse_entry"]  # a checkpoint's config from before the option
    assert NSactorConfig.from_dict(older).fine.coarse_entry == "conv"
    with pytest.raises(ValueError, match="coarse_entry must be one of"):
        FineLevelConfig(grid_size=16, coarse_entry="linear")
