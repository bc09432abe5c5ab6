"""Record ``golden.pt``: the actor's greedy actions and Q-values and the loss's values for weights made from their
names (``tests/helpers/golden.py``), for every configuration in ``GOLDEN_CONFIGS``.

    python tests/agents/artifacts/make_golden.py

Run it only when a change is meant to alter the outputs; ``tests/agents/test_golden.py`` then checks the new ones.
"""

import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "helpers"))

import nsactor.envs  # noqa: E402,F401  (torch before any GL context)
import torch  # noqa: E402
from golden import ACTION_KEYS, BATCH, GOLDEN_CONFIGS, IMAGE_SIZE, Q_KEYS, fill, manifest_entries, synthetic_batch  # noqa: E402
from nsactor.agents.checkpoint import save_checkpoint  # noqa: E402
from nsactor.agents.nsactor import MODEL_SCHEMA_VERSION, NSactorConfig, make_actor, make_loss  # noqa: E402
from nsactor.agents.training import load_policy  # noqa: E402


def merged(base: dict, overrides: dict) -> dict:
    out = dict(base)
    for k, v in overrides.items():
        out[k] = merged(out[k], v) if isinstance(v, dict) else v
    return out


def record(name: str, overrides: dict, batch) -> dict:
    cfg = NSactorConfig.from_dict(merged(NSactorConfig.cpu().to_dict(), overrides))
    loss = make_loss(make_actor(cfg))
    state = {k: fill(k, v.shape, v.dtype) for k, v in loss.state_dict().items()}
    loss.load_state_dict(state)
    payload = {"model_schema": MODEL_SCHEMA_VERSION, "model_config": cfg.to_dict(), "loss_state": state}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "golden.pt"
        save_checkpoint(path, payload)
        actor = load_policy(str(path), record_visuals=True)
    with torch.no_grad():
        out = actor(batch.exclude("action").clone())
    outputs = {"/".join(k) if isinstance(k, tuple) else k: out.get(k).clone() for k in ACTION_KEYS + Q_KEYS
               if k in out.keys(include_nested=True)}
    torch.manual_seed(0)
    loss.train()
    with torch.no_grad():
        values = loss(batch.clone())
    losses = {k: float(v) for k, v in values.items()}
    print(name, {k: round(v, 4) for k, v in losses.items()})
    return {"model_schema": MODEL_SCHEMA_VERSION, "model_config": cfg.to_dict(), "entries": manifest_entries(state),
            "outputs": outputs, "losses": losses}


def main():
    torch.set_num_threads(1)
    batch = synthetic_batch()
    data = {"batch": BATCH, "image_size": IMAGE_SIZE, "configs": {n: record(n, o, batch)
                                                                  for n, o in GOLDEN_CONFIGS.items()}}
    save_checkpoint(HERE / "golden.pt", data)
    print("wrote", HERE / "golden.pt", (HERE / "golden.pt").stat().st_size, "bytes")


if __name__ == "__main__":
    main()
