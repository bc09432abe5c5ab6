"""The actor as TorchRL stages: its parts are TensorDict modules with declared keys, and a TorchRL user can reuse
them under a head of their own (run by a plain ``Collector``, trained by a plain torch optimizer) or replace one."""

import pytest
import torch
from nsactor.agents import keys as A
from nsactor.agents.nsactor import NSactorConfig, make_actor, make_loss
from nsactor.envs import keys as K
from nsactor.envs import make_env
from nsactor.envs.data import CollectionConfig, collect_demos, load_demos
from nsactor.modules.q_heads import global_max_pool
from nsactor.modules.teachers import MiniLMLanguageEncoder
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

TASK = "phone_on_base"


@pytest.fixture(scope="module")
def encoder():
    return MiniLMLanguageEncoder()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect_demos(CollectionConfig(tasks=[TASK], demos_per_task=1, out=str(out), workers=1, seed=0, image_size=64,
                                   nerf_views=0, progress=False))
    return load_demos(out, batch_size=4, seed=0, keyframes_only=True)


@pytest.mark.parametrize("predictor", ["var", "none"])
def test_stages_are_tensordict_modules_with_declared_keys(predictor, demos, encoder):
    cfg = NSactorConfig.cpu(predictor=predictor)
    actor = make_actor(cfg, encoder)
    assert isinstance(actor, TensorDictSequential)
    stages = [actor.prepare, actor.encoder] + ([actor.refiner] if predictor == "var" else []) + [actor.heads]
    assert list(actor.q_network.module) == stages and actor.greedy is actor.module[-1]
    assert (actor.refiner is None) == (predictor == "none")
    assert A.VOLUME in actor.encoder.out_keys and A.POINT_CLOUD in actor.encoder.in_keys
    if predictor == "var":
        assert actor.refiner.in_keys[0] == A.VOLUME and A.ACTION_FIELD in actor.refiner.out_keys
        assert A.ACTION_FIELD in actor.heads.in_keys
    else:
        assert A.VOLUME in actor.heads.in_keys and A.ACTION_FIELD not in actor.heads.in_keys
    # prepare then encoder: the coarse feature volume [B, C, D, D, D]
    with torch.no_grad():
        td = actor.encoder(actor.prepare(demos.sample().exclude(K.ACTION)))
    assert td[A.VOLUME].shape == (4, cfg.feature_channels, cfg.grid_size, cfg.grid_size, cfg.grid_size)


class PositionHead(nn.Module):
    """A user's head: pooled field -> the keyframe position; the rest of the action fixed (open, collisions on)."""

    def __init__(self, channels: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(channels, 64), nn.ReLU(), nn.Linear(64, 3))

    def forward(self, field_BCDDD: torch.Tensor):
        B = field_BCDDD.shape[0]
        position = self.mlp(global_max_pool(field_BCDDD))
        quat = torch.tensor([0.0, 1.0, 0.0, 0.0]).expand(B, 4)  # gripper pointing down
        ones = torch.ones(B, 1, dtype=torch.long)
        return position, quat, ones, ones


def test_a_torchrl_user_puts_the_encoder_and_refiner_under_their_own_head(demos, encoder):
    cfg = NSactorConfig.cpu()
    nsactor = make_actor(cfg, encoder)
    head = TensorDictModule(PositionHead(cfg.feature_channels), in_keys=[A.ACTION_FIELD],
                            out_keys=[(K.ACTION, f) for f in (K.POSITION, K.QUATERNION, K.GRIPPER_OPEN,
                                                             K.IGNORE_COLLISIONS)])
    policy = TensorDictSequential(nsactor.prepare, nsactor.encoder, nsactor.refiner, head)

    # a plain TorchRL collector drives it on the env (SerialEnv: a batch dimension for the stages)
    env_fn = lambda: make_env(TASK, cameras=("front",), image_size=64, nerf_views=0)  # noqa: E731
    collector = Collector(SerialEnv(1, env_fn), policy.eval(), frames_per_batch=2, total_frames=2,
                          auto_register_policy_transforms=False)
    (rollout,) = list(collector)
    collector.shutdown()
    assert rollout[K.ACTION, K.POSITION].shape[-1] == 3 and rollout.numel() == 2

    # one step of the user's objective (position regression) on a demo batch, with a torch optimizer
    policy.train()
    params = [p for p in policy.parameters() if p.requires_grad]
    unet_before = [p.detach().clone() for p in nsactor.encoder.module.unet.parameters()]
    optimizer = torch.optim.Adam(params, lr=1e-3)
    batch = demos.sample()
    label = batch[K.ACTION, K.POSITION].float()
    out = policy(batch.exclude(K.ACTION))
    loss = nn.functional.mse_loss(out[K.ACTION, K.POSITION], label)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    assert torch.isfinite(loss)
    assert any(not torch.equal(a, b) for a, b in zip(unet_before, nsactor.encoder.module.unet.parameters(),
                                                     strict=True))


class ScaledField(nn.Module):
    """A user's refiner of the same keys: ``volume -> action_field`` through one learned 1x1x1 map."""

    def __init__(self, channels: int):
        super().__init__()
        self.mix = nn.Conv3d(channels, channels, 1)

    def forward(self, volume_BCDDD: torch.Tensor):
        return volume_BCDDD + self.mix(volume_BCDDD)


def test_the_full_actor_with_the_refiner_swapped_for_a_users_module(demos, encoder):
    cfg = NSactorConfig.cpu()
    mine = TensorDictModule(ScaledField(cfg.feature_channels), in_keys=[A.VOLUME], out_keys=[A.ACTION_FIELD])
    actor = make_actor(cfg, encoder, refiner=mine)
    assert actor.refiner is mine
    loss = make_loss(actor)
    losses = loss(demos.sample())
    assert float(losses[A.LOSS_TOKEN]) == 0.0  # no token logits: the auxiliary VAR loss is off
    (losses[A.LOSS_TRANS] + losses[A.LOSS_ROT]).backward()
    assert mine.module.mix.weight.grad.abs().sum() > 0  # the heads read the user's field
    actor.eval()
    with torch.no_grad():
        action = actor(demos.sample().exclude(K.ACTION))[K.ACTION]
    assert action[K.POSITION].shape == (4, 3)
    with pytest.raises(ValueError, match="predictor='var'"):
        make_actor(NSactorConfig.cpu(predictor="none"), encoder, refiner=mine)
