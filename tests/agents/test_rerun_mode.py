from pathlib import Path

import pytest
from nsactor.agents.rerun_viz import rerun_mode
from omegaconf import OmegaConf

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def test_rerun_mode_reads_yaml_off_as_off():
    assert rerun_mode(False) == "off" and rerun_mode("off") == "off" and rerun_mode(None) == "off"
    assert rerun_mode("save") == "save" and rerun_mode("spawn") == "spawn"
    with pytest.raises(ValueError, match="'sve'"):
        rerun_mode("sve")


@pytest.mark.parametrize("recipe", ["bc_multitask.yaml", "evaluate.yaml"])
def test_recipes_default_to_no_rerun_recording(recipe):
    assert rerun_mode(OmegaConf.load(RECIPES / recipe).rerun) == "off"
