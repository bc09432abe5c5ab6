"""torchrun + DistributedDataParallel: two processes compute the one-process step on the same global batch, and a
distributed run's checkpoint resumes exactly."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from nsactor.agents.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[2]
TORCHRUN = str(Path(sys.executable).with_name("torchrun"))
# Model-internal noise (the fine cube's training jitter, the transformer's condition dropout and stochastic depth) is
# drawn per process, as dropout is under DDP; it is turned off so that the two runs must agree to rounding.
ARGS = ["tasks=[phone_on_base,slide_block_to_color_target]", "demos_per_task=2", "data.image_size=64",
        "data.nerf_views=3", "data.nerf_image_size=16", "data.augment_every=0", "tokenizer.pretrain_steps=5",
        "tokenizer.batch_size=8", "progress=false", "train.batch_size=4", "train.warmup_steps=2",
        "train.log_every=1", "train.checkpoint_every=1", "train.eval_every=0", "eval.episodes_per_task=0",
        "threads=1", "+model.overrides.fine.jitter=0", "+model.overrides.transformer.cond_drop_rate=0",
        "+model.overrides.transformer.drop_path_rate=0"]


def _run(cmd, timeout=600):
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc


def _single(out, steps, data, *extra):
    return _run([sys.executable, "recipes/bc_multitask.py", *ARGS, f"data.dir={data}", f"out={out}",
                 f"train.steps={steps}", *extra])


def _torchrun(out, steps, data, *extra):
    return _run([TORCHRUN, "--standalone", "--nproc_per_node=2", "recipes/bc_multitask.py", *ARGS,
                 f"data.dir={data}", f"out={out}", f"train.steps={steps}", "train.distributed=true", *extra])


# The bias of each translation map's last conv adds one constant to every voxel's logit, which the softmax over the
# volume ignores: its gradient is zero in exact arithmetic, so LAMB's normalised first step moves it by the sign of
# rounding noise alone (measured: 8e-5 apart between one and two processes while every other tensor agrees to 2e-6).
GRADIENT_FREE = re.compile(r"q_heads\.trans\.\d+\.2\.bias$")


def _max_param_diff(a, b, skip: re.Pattern | None = None) -> float:
    sa, sb = a["loss_state"], b["loss_state"]
    assert sa.keys() == sb.keys()
    return max((sa[k].double() - sb[k].double()).abs().max().item() for k in sa
               if sa[k].is_floating_point() and sa[k].numel() and not (skip and skip.search(k)))


def _max_gradient_diff(a, b) -> float:
    """Largest difference of LAMB's first moments (after one step: (1 - beta1) times the clipped mean gradient, what
    the gradient all-reduce decides), relative to the largest first moment."""
    ma = [s["exp_avg"].double() for s in a["optimizer"]["state"].values()]
    mb = [s["exp_avg"].double() for s in b["optimizer"]["state"].values()]
    assert len(ma) == len(mb) and ma
    return max((x - y).abs().max().item() for x, y in zip(ma, mb, strict=True)) / max(x.abs().max().item() for x in ma)


@pytest.fixture(scope="module")
def one_process(tmp_path_factory, small_demos):
    root = tmp_path_factory.mktemp("ddp")
    # the recipe tests' demos (the same data settings, collected here only if no recipe test has yet); the tokenizer
    # is pretrained once
    _single(root / "one", 1, small_demos)
    return root


@pytest.fixture(scope="module")
def two_processes(one_process, small_demos):
    """One torchrun step on the same data and frozen tokenizer (the resume test continues a copy of it)."""
    root = one_process
    (root / "two").mkdir()
    shutil.copy(root / "one" / "tokenizer.pt", root / "two" / "tokenizer.pt")  # the same frozen tokenizer
    return root, _torchrun(root / "two", 1, small_demos)


def test_two_processes_match_one_on_the_first_step(two_processes):
    root, proc = two_processes
    assert "2 processes, 2 rows each of the global batch 4" in proc.stdout
    one = load_checkpoint(root / "one" / "checkpoints" / "final.pt")
    two = load_checkpoint(root / "two" / "checkpoints" / "final.pt")
    assert one["step"] == two["step"] == 1
    assert abs(one["metrics"]["train"]["loss"] - two["metrics"]["train"]["loss"]) < 1e-5
    assert _max_gradient_diff(one, two) < 1e-4  # measured 1.5e-6; a missing or summed all-reduce gives ~1
    assert _max_param_diff(one, two, skip=GRADIENT_FREE) < 1e-5
    # rank 0 alone wrote: one set of logs and checkpoints
    assert sorted(p.name for p in (root / "two" / "checkpoints").iterdir()) == ["final.pt", "last.pt"]


def test_distributed_checkpoint_resumes_exactly(two_processes, small_demos):
    root, _ = two_processes
    (root / "straight").mkdir()
    shutil.copy(root / "one" / "tokenizer.pt", root / "straight" / "tokenizer.pt")
    _torchrun(root / "straight", 2, small_demos)
    shutil.copytree(root / "two", root / "resumed")  # a finished 1-step torchrun run, resumed to step 2
    proc = _torchrun(root / "resumed", 2, small_demos, "resume=true")
    assert "resumed from" in proc.stdout and "at step 1" in proc.stdout
    straight = load_checkpoint(root / "straight" / "checkpoints" / "final.pt")
    resumed = load_checkpoint(root / "resumed" / "checkpoints" / "final.pt")
    assert straight["step"] == resumed["step"] == 2
    assert abs(straight["metrics"]["train"]["loss"] - resumed["metrics"]["train"]["loss"]) < 1e-5
    assert _max_param_diff(straight, resumed) < 1e-5
    assert torch.equal(torch.as_tensor(straight["sampler_rng"]), torch.as_tensor(resumed["sampler_rng"]))


def test_distributed_without_torchrun_is_refused_with_the_command(tmp_path):
    proc = subprocess.run([sys.executable, "recipes/bc_multitask.py", "train.distributed=true", f"out={tmp_path}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "torchrun --nproc_per_node=2 recipes/bc_multitask.py train.distributed=true" in proc.stderr
