"""Every option of every config group composes with the training config."""

from pathlib import Path

import pytest
from config_helpers import CONF_DIR
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from endosfm3d.lit_module import INTRINSICS_SOURCES

GROUPS = [
    "data",
    "model",
    "model/depth",
    "model/adapter",
    "model/pose",
    "model/intrinsics",
    "model/flow",
    "loss",
    "trainer",
    "logger",
    "callbacks",
]


def _options():
    conf = Path(CONF_DIR)
    for group in GROUPS:
        for f in sorted((conf / group).glob("*.yaml")):
            yield f"{group}={f.stem}"
    for f in sorted((conf / "experiment").glob("*.yaml")):
        yield f"+experiment={f.stem}"


@pytest.mark.parametrize("override", list(_options()))
def test_config_composes_and_resolves(override):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[override], return_hydra_config=True)
    cfg.paths.output_dir = "/tmp/endosfm3d-compose"
    container = OmegaConf.to_container(cfg.model, resolve=True)
    assert container["_target_"] == "endosfm3d.lit_module.SfMLitModule"
    assert container["intrinsics"] in INTRINSICS_SOURCES
    # a learnable camera exactly when the intrinsics are "global"
    assert ("camera" in container) == (container["intrinsics"] == "global")
    assert "_target_" in cfg.data


def test_experiment_rows_select_their_axes():
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["+experiment=dora_mha_predK"])
    assert cfg.model.intrinsics == "predicted"
    assert cfg.model.pose.attention_after == [1, 2, 3, 4]
    assert cfg.model.adapter.use_dora is True
    assert cfg.model.flow is not None
