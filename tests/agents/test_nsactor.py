"""NSactor actor/loss contracts, gradient paths, KV-cache equivalence, greedy round trip and an overfit check."""

import pytest
import torch
from nsactor.agents import keys as A
from nsactor.agents.nsactor import (
    LOSS_KEYS,
    GreedyAction,
    NSactorConfig,
    NSactorLoss,
    attach_language,
    lang_table,
    make_actor,
    make_loss,
    make_optimizer,
    translation_index,
)
from nsactor.envs import keys as K
from nsactor.envs import make_env
from nsactor.envs.collection import CollectionConfig, collect_demos
from nsactor.envs.dataset import ROT_BINS, load_demos
from nsactor.envs.geometry import point_to_voxel_index, quat_to_discrete_euler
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
    return attach_language(ds.sample(), lang_table(ds.instructions, encoder)), ds


def _agent(encoder, ds, **overrides):
    torch.manual_seed(0)
    cfg = NSactorConfig.cpu(**overrides)
    actor = make_actor(cfg, encoder)
    return cfg, actor, make_loss(actor, SemanticLabelTeacher(ds.semantic_labels, encoder))


def test_loss_returns_named_losses_and_does_not_mutate_its_input(demos, encoder):
    batch, ds = _batch(demos, encoder)
    _, _, loss = _agent(encoder, ds)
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
    net = actor.net

    def grad_norm(m):
        return sum(float(p.grad.abs().sum()) for p in m.parameters() if p.grad is not None)

    # the expander starts at zero (v_ns = 0), so the transformer gets its first gradient through it once the
    # expander's output weights are non-zero; check both facts
    assert grad_norm(net.encoder) > 0 and grad_norm(net.heads) > 0 and grad_norm(net.expander) > 0
    for p in net.parameters():
        p.grad = None
    with torch.no_grad():
        net.expander.expand.weight.normal_(0, 0.1)
    out = loss(batch)
    (out[A.LOSS_TRANS] + out[A.LOSS_ROT] + out[A.LOSS_OPEN] + out[A.LOSS_COLLIDE]).backward()
    assert grad_norm(net.transformer) > 0
    assert grad_norm(net.condenser) > 0  # through the straight-through teacher input
    assert all(p.grad is None for p in net.tokenizer.parameters())  # frozen


def test_observation_drives_the_next_scale_branch(demos, encoder):
    batch, ds = _batch(demos, encoder, n=2)
    _, actor, _ = _agent(encoder, ds)
    net = actor.net
    with torch.no_grad():
        net.expander.expand.weight.normal_(0, 0.1)
        td = actor.prepare(batch.copy())
        v = net.encoder(td[A.VOXELS])
        vns_a = net.next_scale_refine(v, td[A.VOXELS], td[A.LANG_EMBEDDING])[0]
        vox_b = td[A.VOXELS].flip(2)  # a different observation (mirrored scene)
        vns_b = net.next_scale_refine(net.encoder(vox_b), vox_b, td[A.LANG_EMBEDDING])[0]
    assert (vns_a - vns_b).abs().max() > 1e-4


def test_kv_cached_inference_equals_teacher_forced(demos, encoder):
    batch, ds = _batch(demos, encoder, n=2)
    _, actor, _ = _agent(encoder, ds)
    actor.eval()
    net = actor.net
    with torch.no_grad():
        net.expander.expand.weight.normal_(0, 0.1)
        td = actor.prepare(batch.copy())
        a = net(td[A.VOXELS], td[A.LANG_EMBEDDING], td[K.PROPRIO], cached=False)
        b = net(td[A.VOXELS], td[A.LANG_EMBEDDING], td[K.PROPRIO], cached=True)
    for x, y in zip(a[:4], b[:4], strict=True):
        assert (x - y).abs().max() <= 1e-4


def test_greedy_action_round_trips_the_labels(demos, encoder):
    batch, ds = _batch(demos, encoder, n=8)
    cfg = NSactorConfig.cpu()
    D = cfg.grid_size
    idx = translation_index(batch[K.ACTION, K.POSITION], cfg.bounds, D)
    q = TensorDict({
        A.Q_TRANS: torch.nn.functional.one_hot(idx, D**3).float().reshape(-1, D, D, D),
        A.Q_ROT: torch.nn.functional.one_hot(batch[K.ACTION, ROT_BINS], 72).float(),
        A.Q_OPEN: torch.nn.functional.one_hot(batch[K.ACTION, K.GRIPPER_OPEN].reshape(-1), 2).float(),
        A.Q_COLLIDE: torch.nn.functional.one_hot(batch[K.ACTION, K.IGNORE_COLLISIONS].reshape(-1), 2).float(),
    }, batch_size=[8])
    act = GreedyAction(cfg)(q)[K.ACTION]
    torch.testing.assert_close(torch.from_numpy(point_to_voxel_index(act[K.POSITION], cfg.bounds, D)),
                               torch.from_numpy(point_to_voxel_index(batch[K.ACTION, K.POSITION], cfg.bounds, D)))
    assert torch.equal(torch.from_numpy(quat_to_discrete_euler(act[K.QUATERNION].numpy())), batch[K.ACTION, ROT_BINS])
    assert torch.equal(act[K.GRIPPER_OPEN], batch[K.ACTION, K.GRIPPER_OPEN])
    assert torch.equal(act[K.IGNORE_COLLISIONS], batch[K.ACTION, K.IGNORE_COLLISIONS])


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
    """The "it really learns" check: 100% action accuracy on 8 fixed transitions within 300 steps."""
    batch, ds = _batch(demos, encoder, n=8, seed=3)
    _, _, loss = _agent(encoder, ds, predictor=predictor)
    opt = make_optimizer(loss, lr=1e-3)
    hit = None
    for step in range(300):
        out = loss(batch)
        opt.zero_grad()
        NSactorLoss.total(out).backward()
        opt.step()
        accs = [float(out[k]) for k in ("acc_trans", "acc_rot", "acc_open", "acc_collide")]
        if all(a == 1.0 for a in accs):
            hit = step
            break
    assert hit is not None, f"accuracies after 300 steps: {accs}"
