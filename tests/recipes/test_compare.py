"""compare.py: the report from finished runs (paired difference, compare.json) and the equal-wall-time budget."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[2]
TASKS = ("turn_tap", "phone_on_base")


def _fake_run(d: Path, predictor: str, seed: int, steps: int, wins: dict[str, list[bool]]):
    d.mkdir(parents=True)
    episodes = [{"task": t, "index": i, "seed": 1000 + 7 * i + len(t), "success": s, "keyframes": 3}
                for t, ss in wins.items() for i, s in enumerate(ss)]
    final = {t: sum(ss) / len(ss) for t, ss in wins.items()}
    method = "NSactor" if predictor == "var" else f"predictor={predictor}"
    (d / "run.json").write_text(json.dumps({"method": method, "seed": seed, "final": final, "history": [],
                                            "generalization": {}, "demos_per_task": 10, "steps": steps,
                                            "episodes_per_task": 4, "generalization_episodes": 0}))
    (d / "eval.json").write_text(json.dumps({"episodes": episodes}))


def _compare_module():
    """recipes/compare.py as a module (its functions, without a subprocess)."""
    spec = importlib.util.spec_from_file_location("compare_recipe", ROOT / "recipes" / "compare.py")
    compare = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compare)
    return compare


def _compare(*args):
    proc = subprocess.run([sys.executable, "recipes/compare.py", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return proc


def test_report_of_finished_runs_pairs_seeds_and_writes_compare_json(tmp_path):
    good, bad = [True, True, True, False], [True, False, False, False]
    _fake_run(tmp_path / "var_seed0", "var", 0, 10, {t: good for t in TASKS})
    _fake_run(tmp_path / "none_seed0", "none", 0, 10, {t: bad for t in TASKS})
    _fake_run(tmp_path / "var_seed1", "var", 1, 10, {t: good for t in TASKS})  # its ablation run is not done
    logs = tmp_path / "var_seed0" / "logs" / "train" / "scalars" / "train"
    logs.mkdir(parents=True)
    (logs / "acc_rot_1.csv").write_text("25,0.2\n50,0.8\n")  # the last 10% of 50 steps: step 50
    _compare(f"out={tmp_path}", "seeds=[0,1]", "run_missing=false", "n_boot=300")
    report = json.loads((tmp_path / "compare.json").read_text())
    assert report["seeds"] == [0, 1] and report["success"]["NSactor"]["0"] == {t: 0.75 for t in TASKS}
    assert set(report["success"]["predictor=none"]) == {"0"}
    assert report["difference"]["mean"] == 0.5  # only seed 0 is paired: 0.75 - 0.25 on both tasks
    assert report["difference"]["ci_low"] <= 0.5 <= report["difference"]["ci_high"]
    assert report["equal_steps"]["difference"]["none"]["per_seed"] == {"0": 0.5}
    text = (tmp_path / "results.md").read_text()
    assert "Paired difference, equal steps" in text and "+50.0 points" in text
    assert report["equal_steps"]["fit"] == {"NSactor": {"acc_rot_1": {"mean": 0.8, "std": 0.0, "seeds": 1}}}
    assert report["equal_steps"]["fit_through_training"]["NSactor"]["0"]["1.0"] == {"acc_rot_1": 0.8}
    assert "Fit through training, equal steps" in text and (tmp_path / "fit_curves_steps.png").exists()
    assert "Training fit, equal steps" in text and "| NSactor | 0.800 +- 0.000 |" in text
    assert (tmp_path / "success_per_task_steps.png").exists()


def test_equal_time_budget_gives_the_ablation_steps_times_the_ratio(tmp_path):
    _fake_run(tmp_path / "var_seed0", "var", 0, 10, {t: [True, False] for t in TASKS})
    _fake_run(tmp_path / "none_time_seed0", "none", 0, 15, {t: [True, True] for t in TASKS})
    _compare(f"out={tmp_path}", "seeds=[0]", "budget=time", "time_ratio=1.5", "run_missing=false", "n_boot=100",
             "overrides=['train.steps=10']")
    report = json.loads((tmp_path / "compare.json").read_text())
    assert report["equal_time"]["steps"] == {"var": 10, "none": 15}
    assert report["equal_time"]["time_ratio"] == {"ratio": 1.5, "source": "given"}
    assert report["equal_time"]["difference"]["none"]["mean"] == -0.5
    assert "equal_steps" not in report and "Paired difference, equal wall time" in (tmp_path / "results.md").read_text()
    # an equal-steps call later keeps the ratio, and a resumed equal-time call uses it instead of measuring again
    _fake_run(tmp_path / "none_seed0", "none", 0, 10, {t: [True, False] for t in TASKS})
    _compare(f"out={tmp_path}", "seeds=[0]", "budget=steps", "run_missing=false", "n_boot=100")
    assert json.loads((tmp_path / "compare.json").read_text())["equal_time"]["time_ratio"]["ratio"] == 1.5
    _compare(f"out={tmp_path}", "seeds=[0]", "budget=time", "run_missing=false", "n_boot=100",
             "overrides=['train.steps=10']")
    kept = json.loads((tmp_path / "compare.json").read_text())["equal_time"]
    assert kept["time_ratio"] == {"ratio": 1.5, "source": "kept from an earlier call"} and kept["steps"]["none"] == 15


def test_missing_runs_are_launched_in_pairs_with_the_time_budget_steps(tmp_path, monkeypatch):
    compare = _compare_module()
    launched = []
    monkeypatch.setattr(compare.subprocess, "run", lambda cmd, check: launched.append(cmd[2:]))
    cfg = OmegaConf.create({"seeds": [0, 1], "methods": ["var", "none"], "overrides": ["train.steps=10"],
                            "run_missing": True})
    _fake_run(tmp_path / "var_seed0", "var", 0, 10, {"turn_tap": [True]})
    compare.train_missing(cfg, tmp_path, "steps", {"var": 10, "none": 10})
    assert [(c[1], c[2]) for c in launched] == [("model.predictor=none", "seed=0"), ("model.predictor=var", "seed=1"),
                                                ("model.predictor=none", "seed=1")]  # finished runs are reused
    launched.clear()
    compare.train_missing(cfg, tmp_path, "time", {"var": 10, "none": 15})
    # the ablation runs again with the equal-time steps; the reference's unfinished run is its equal-steps one
    assert [(c[1], c[2], c[-1]) for c in launched] == [
        ("model.predictor=none", "seed=0", "train.steps=15"), ("model.predictor=var", "seed=1", "resume=true"),
        ("model.predictor=none", "seed=1", "train.steps=15")]
    assert [c[3] for c in launched] == [f"out={tmp_path / 'none_time_seed0'}", f"out={tmp_path / 'var_seed1'}",
                                        f"out={tmp_path / 'none_time_seed1'}"]
    assert compare.bc_config(["train.steps=7", "+x=1"]).train.steps == 7


def test_time_ratio_from_the_equal_steps_runs_own_step_times(tmp_path):
    compare = _compare_module()
    cfg = OmegaConf.create({"seeds": [0, 1], "methods": ["var", "none"], "time_ratio": "runs"})
    for method, seed, ms in (("var", 0, 300.0), ("var", 1, 260.0), ("none", 0, 200.0)):
        _fake_run(tmp_path / f"{method}_seed{seed}", method, seed, 10, {"turn_tap": [True]})
        # where bc_multitask writes them (a smoke test below checks that it does)
        ev = json.loads((tmp_path / f"{method}_seed{seed}" / "eval.json").read_text())
        (tmp_path / f"{method}_seed{seed}" / "eval.json").write_text(json.dumps(ev | {"timings": {"step_ms": ms}}))
    ratio = compare.time_ratio(cfg, tmp_path, OmegaConf.create({}))
    assert ratio["source"] == "runs" and ratio["ratio"] == 280.0 / 200.0 and ratio["runs"] == {"var": 2, "none": 1}
    assert compare.time_budget_steps(cfg, OmegaConf.create({"train": {"steps": 1000}}), ratio) == {"var": 1000,
                                                                                                    "none": 1400}
    (tmp_path / "none_seed0" / "run.json").unlink()
    with pytest.raises(ValueError, match=r"none for \['none'\]"):
        compare.time_ratio(cfg, tmp_path, OmegaConf.create({}))
    with pytest.raises(ValueError, match="'fast'"):
        compare.time_ratio(OmegaConf.create({"time_ratio": "fast"}), tmp_path, OmegaConf.create({}))


def _fake_eval(d: Path, eval_seed: int, wins: dict[str, list[bool]]):
    (d / f"eval_seed{eval_seed}").mkdir()
    episodes = [{"task": t, "index": i, "seed": eval_seed + 7 * i + len(t), "success": s, "keyframes": 3}
                for t, ss in wins.items() for i, s in enumerate(ss)]
    tasks = {t: {"success_rate": sum(ss) / len(ss)} for t, ss in wins.items()}
    (d / f"eval_seed{eval_seed}" / "eval.json").write_text(json.dumps({"tasks": tasks, "episodes": episodes}))


def test_further_evaluation_seeds_average_the_tables_and_pool_the_paired_episodes(tmp_path):
    for seed in (0, 1):
        _fake_run(tmp_path / f"var_seed{seed}", "var", seed, 10, {t: [True, True, False, False] for t in TASKS})
        _fake_run(tmp_path / f"none_seed{seed}", "none", seed, 10, {t: [True, False, False, False] for t in TASKS})
        _fake_eval(tmp_path / f"var_seed{seed}", 2000, {t: [True, True, True, True] for t in TASKS})
    _fake_eval(tmp_path / "none_seed0", 2000, {t: [False, False, False, False] for t in TASKS})  # seed 1: not yet
    _compare(f"out={tmp_path}", "seeds=[0,1]", "run_missing=false", "n_boot=200", "eval_seeds=[1000,2000]")
    report = json.loads((tmp_path / "compare.json").read_text())
    assert report["eval_seeds"] == [1000, 2000]
    # training seed 0 pools both evaluation seeds: NSactor (0.5 + 1.0) / 2, the ablation (0.25 + 0) / 2
    assert report["success"]["NSactor"]["0"] == {t: 0.75 for t in TASKS}
    assert report["success"]["predictor=none"]["0"] == {t: 0.125 for t in TASKS}
    # training seed 1: the ablation lacks seed 2000, so both methods stay on their own seed-1000 episodes
    assert report["success"]["NSactor"]["1"] == {t: 0.5 for t in TASKS}
    per_seed = report["equal_steps"]["difference"]["none"]["per_seed"]
    assert per_seed == {"0": pytest.approx(0.625), "1": pytest.approx(0.25)}
    assert report["equal_steps"]["difference"]["none"]["episodes"] == 2 * 8 + 2 * 4
    # the table says its rates are means over evaluation seeds, here not the same for every run
    text = (tmp_path / "results.md").read_text()
    assert "per task and seed, on the evaluation seeds each run has (their mean" in text


def test_further_evaluation_seeds_are_run_on_each_final_checkpoint_as_the_run_evaluated(tmp_path, monkeypatch):
    compare = _compare_module()
    launched = []
    monkeypatch.setattr(compare.subprocess, "run", lambda cmd, check: launched.append(cmd[1:]))
    cfg = OmegaConf.create({"seeds": [0], "methods": ["var", "none"], "run_missing": True,
                            "eval_seeds": [1000, 2000, 3000]})
    bc = compare.bc_config([])
    _fake_run(tmp_path / "var_seed0", "var", 0, 10, {"turn_tap": [True]})
    _fake_eval(tmp_path / "var_seed0", 3000, {"turn_tap": [True]})  # done: not evaluated again
    for method in cfg.methods:  # the ablation's run is not finished: nothing for it
        compare.evaluate_run(cfg, tmp_path / f"{method}_seed0", bc)
    assert len(launched) == 1 and launched[0][0].endswith("evaluate.py")
    assert launched[0][1:] == [f"checkpoint={tmp_path / 'var_seed0' / 'checkpoints' / 'final.pt'}", "tasks=train",
                               "episodes_per_task=25", "seed=2000", f"out={tmp_path / 'var_seed0' / 'eval_seed2000'}",
                               "workers=2", "max_keyframes=25", "cameras=[front]", "image_size=128", "progress=true"]
    with pytest.raises(ValueError, match=r"start with the runs' eval.seed 1000, got \[2000, 1000\]"):
        compare.eval_seeds(OmegaConf.create({"eval_seeds": [2000, 1000]}), bc)
