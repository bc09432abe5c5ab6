"""The actor and loss compute what the recorded code computed: checkpoints rebuilt from ``artifacts/golden.pt``'s
manifest (recorded in the schema-3 layout, one network behind the input preparation) load through
``load_policy`` / ``load_training_checkpoint`` (the schema migration) and give the recorded actions, Q-values and
losses; the migrated optimizer state lines up with the parameters it belongs to."""

import sys
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "helpers"))

from golden import ACTION_KEYS, Q_KEYS, filled_state, synthetic_batch  # noqa: E402
from nsactor.agents.checkpoint import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from nsactor.agents.nsactor import MODEL_SCHEMA_VERSION, NSactorConfig, make_actor, make_loss  # noqa: E402
from nsactor.agents.training import load_policy, load_training_checkpoint  # noqa: E402

GOLDEN = load_checkpoint(HERE / "artifacts" / "golden.pt")
TOL = {"atol": 1e-5, "rtol": 1e-5}


@pytest.fixture(scope="module")
def batch():
    return synthetic_batch(GOLDEN["batch"], GOLDEN["image_size"])


def _checkpoint(tmp_path, rec, optimizer=None) -> Path:
    path = tmp_path / "recorded.pt"
    save_checkpoint(path, {"model_schema": rec["model_schema"], "model_config": rec["model_config"],
                           "loss_state": filled_state(rec["entries"]), "optimizer": optimizer})
    return path


def test_the_artifact_is_an_older_layout():
    # the migration path is what is exercised: the record is schema 3, this code writes a newer one
    assert {rec["model_schema"] for rec in GOLDEN["configs"].values()} == {3} and MODEL_SCHEMA_VERSION > 3


@pytest.mark.parametrize("name", sorted(GOLDEN["configs"]))
def test_actions_and_q_values_equal_the_recorded_ones(name, batch, tmp_path):
    torch.set_num_threads(1)
    rec = GOLDEN["configs"][name]
    actor = load_policy(str(_checkpoint(tmp_path, rec)), record_visuals=True)
    assert (actor.refiner is None) == (rec["model_config"]["predictor"] == "none")
    with torch.no_grad():
        out = actor(batch.exclude("action").clone())
    for key in ACTION_KEYS + Q_KEYS:
        flat = "/".join(key) if isinstance(key, tuple) else key
        if flat not in rec["outputs"]:
            assert key not in out.keys(include_nested=True), key
            continue
        torch.testing.assert_close(out.get(key), rec["outputs"][flat], **TOL, msg=f"{name}: {flat}")


@pytest.mark.parametrize("name", sorted(GOLDEN["configs"]))
def test_loss_values_equal_the_recorded_ones(name, batch, tmp_path):
    torch.set_num_threads(1)
    rec = GOLDEN["configs"][name]
    cfg = NSactorConfig.from_dict(rec["model_config"])
    loss = make_loss(make_actor(cfg))
    data = load_training_checkpoint(_checkpoint(tmp_path, rec), loss)
    loss.load_state_dict(data["loss_state"])
    torch.manual_seed(0)
    loss.train()
    with torch.no_grad():
        values = loss(batch.clone())
    assert set(values.keys()) == set(rec["losses"])
    for key, expected in rec["losses"].items():
        assert float(values[key]) == pytest.approx(expected, rel=1e-5, abs=1e-5), (name, key)


def test_migrated_optimizer_state_follows_its_parameters(tmp_path):
    """A schema-3 optimizer indexes its state in schema 3's parameter order (the heads before the refiner); after
    the migration every state tensor sits on the parameter it was made for (marked by the parameter's old name)."""
    rec = GOLDEN["configs"]["cpu"]
    loss = make_loss(make_actor(NSactorConfig.from_dict(rec["model_config"])))
    trainable = {n for n, p in loss.named_parameters() if p.requires_grad}
    # which schema-3 names are trainable: the migrated key of each entry, in the schema-3 order
    renamed = load_training_checkpoint(_checkpoint(tmp_path, rec))["loss_state"]
    old_names = [name for (name, _, _), new in zip(rec["entries"], renamed, strict=True) if new in trainable]
    new_of_old = {name: new for (name, _, _), new in zip(rec["entries"], renamed, strict=True)}
    assert len(old_names) == len(trainable)
    shapes = dict((n, s) for n, s, _ in rec["entries"])
    state = {i: {"step": torch.tensor(float(i)), "exp_avg": torch.full(shapes[n], float(i))}
             for i, n in enumerate(old_names)}
    optim = {"state": state, "param_groups": [{"lr": 1e-3, "params": list(range(len(old_names)))}]}
    data = load_training_checkpoint(_checkpoint(tmp_path, rec, optim), loss)
    names = [n for n, p in loss.named_parameters() if p.requires_grad]
    assert [new_of_old[n] for n in old_names] != names  # the orders do differ: the test checks a real permutation
    for j, name in enumerate(names):
        i = old_names.index(next(o for o in old_names if new_of_old[o] == name))
        assert float(data["optimizer"]["state"][j]["step"]) == i
        assert data["optimizer"]["state"][j]["exp_avg"].shape == dict(loss.named_parameters())[name].shape


def test_older_schemas_are_refused(tmp_path):
    rec = dict(GOLDEN["configs"]["cpu"], model_schema=2)
    with pytest.raises(CheckpointError, match="schema version 2"):
        load_policy(str(_checkpoint(tmp_path, rec)))
