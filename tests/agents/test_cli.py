"""cli.py: a recipe that stops on a user's mistake prints one ``error:`` line and exits 1; bugs keep the traceback."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from nsactor.agents.checkpoint import CheckpointError
from nsactor.agents.cli import TRACEBACK_ENV, one_line, report_user_errors
from nsactor.envs.data.storage import DatasetError

ROOT = Path(__file__).resolve().parents[2]


def _raising(err: BaseException):
    def main(cfg):
        raise err

    return report_user_errors(main)


@pytest.mark.parametrize("err", [DatasetError("/data/x: missing dataset metadata"),
                                 CheckpointError("/runs/a.pt: checkpoint file not found"),
                                 ValueError("budget must be one of ('steps', 'time', 'both'), got 'bad'"),
                                 FileNotFoundError("checkpoint '/runs/b.pt' does not exist")])
def test_user_errors_become_one_line_and_exit_status_1(err, capsys, monkeypatch):
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    with pytest.raises(SystemExit) as stop:
        _raising(err)({})
    assert stop.value.code == 1
    assert capsys.readouterr().err == f"error: {err}\n"


def test_a_multi_line_message_is_printed_on_one_line():
    assert one_line(DatasetError("bad pickle\n  (episode 3; rerun with skip_bad=true)")) == \
        "error: bad pickle (episode 3; rerun with skip_bad=true)"


def test_the_traceback_env_var_and_other_exceptions_keep_the_exception(monkeypatch):
    monkeypatch.setenv(TRACEBACK_ENV, "1")
    with pytest.raises(DatasetError, match="metadata"):
        _raising(DatasetError("metadata"))({})
    monkeypatch.delenv(TRACEBACK_ENV)
    with pytest.raises(RuntimeError, match="a bug"):  # not the user's to mend: Hydra reports it as before
        _raising(RuntimeError("a bug"))({})
    assert report_user_errors(lambda cfg: cfg["x"])({"x": 3}) == 3


def test_a_recipe_on_a_folder_without_data_prints_one_line(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in (TRACEBACK_ENV, "HYDRA_FULL_ERROR")}
    proc = subprocess.run([sys.executable, "recipes/import_rlbench.py", f"src={tmp_path}", f"out={tmp_path / 'out'}",
                           "progress=false"], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert proc.stderr.splitlines() == [f"error: {tmp_path}: no task folders with all_variations/ or variation<V>/ "
                                        "inside"], proc.stderr[-3000:]
