"""reporting.py: one ``scalars.csv`` per run that reads back like TorchRL's per-scalar CSVs, and the smoothed curves."""

import numpy as np
import pytest
from nsactor.agents.reporting import SCALARS_FILE, make_logger, read_csv_logger, smooth, training_curves


def test_smooth_starts_at_the_first_value_keeps_a_constant_and_damps_noise():
    assert smooth([3.0, 3.0, 3.0]).tolist() == pytest.approx([3.0, 3.0, 3.0])
    assert smooth([1.0, 0.0], 0.0).tolist() == [1.0, 0.0]  # weight 0: the values themselves
    assert smooth([0.0, 1.0], 0.5).tolist() == pytest.approx([0.0, 2 / 3])  # bias-corrected: (0.5*0 + 1) / 1.5
    rng = np.random.default_rng(0)
    noisy = (rng.random(400) < 0.6).astype(float)  # batch-8 accuracies jump between 0 and 1
    s = smooth(noisy, 0.9)
    assert s[0] == noisy[0] and np.std(s[50:]) < 0.5 * np.std(noisy[50:])
    assert abs(s[50:].mean() - 0.6) < 0.1
    with pytest.raises(ValueError, match=r"weight must be in \[0, 1\), got 1.0"):
        smooth([1.0], 1.0)


def test_the_csv_logger_writes_one_file_per_run_that_reads_back(tmp_path):
    logger = make_logger("csv", tmp_path / "logs", "train")
    for step in (1, 2, 3):
        logger.log_scalar("train/loss", 1.0 / step, step=step)
        logger.log_scalar("train/acc_trans", 0.5, step=step)
    csvs = sorted(p.relative_to(tmp_path) for p in (tmp_path / "logs").rglob("*.csv"))
    assert [p.name for p in csvs] == [SCALARS_FILE]
    # a resumed run appends to the same file; a line cut by a kill is skipped
    with open(tmp_path / csvs[0], "a") as fh:
        fh.write("4,train/lo")
    logger2 = make_logger("csv", tmp_path / "logs", "train")
    logger2.log_scalar("train/loss", 0.2, step=5)
    series = read_csv_logger(tmp_path / "logs")
    assert series["train/loss"] == [(1, 1.0), (2, 0.5), (3, pytest.approx(1 / 3)), (5, 0.2)]
    assert series["train/acc_trans"] == [(1, 0.5), (2, 0.5), (3, 0.5)]


def test_torchrl_per_scalar_csvs_still_read(tmp_path):
    folder = tmp_path / "logs" / "train" / "scalars" / "train"
    folder.mkdir(parents=True)
    (folder / "loss.csv").write_text("2,0.5\n1,1.0\n")
    assert read_csv_logger(tmp_path / "logs") == {"train/loss": [(1, 1.0), (2, 0.5)]}


def test_training_curves_draw_raw_and_smoothed(tmp_path):
    series = {"train/acc_trans": [(i, float(i % 2)) for i in range(50)], "eval/success": [(10, 0.2), (50, 0.4)]}
    training_curves(series, tmp_path / "acc.png", keys=list(series))
    assert (tmp_path / "acc.png").stat().st_size > 1000


def test_the_results_table_says_when_its_rates_are_means_over_evaluation_seeds():
    from nsactor.agents.reporting import results_markdown

    run = {"method": "NSactor", "seed": 0, "steps": 10, "demos_per_task": 2, "episodes_per_task": 25,
           "final": {"turn_tap": 0.5}, "history": [], "generalization": {}}
    assert "25 evaluation episodes per task and seed, fixed" in results_markdown([run])
    text = results_markdown([run | {"eval_seeds": [1000, 2000]}, run | {"seed": 1, "eval_seeds": [1000, 2000]}])
    assert "per task and seed, on each of evaluation seeds [1000, 2000] (their mean; Table III on the first)" in text
