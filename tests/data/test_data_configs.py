"""The data configs: shared keys from conf/data/shared, each DataModule built from its config."""

from __future__ import annotations

import pytest
from config_helpers import CONF_DIR
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from endosfm3d.data.c3vd import C3VDDataModule
from endosfm3d.data.folder import FolderDataModule
from endosfm3d.data.hamlyn import HamlynDataModule
from endosfm3d.data.scared import ScaredDataModule
from endosfm3d.data.synthetic import SyntheticDataModule

# name: (class, height, width, batch_size, num_workers, test_frame_ids)
DATA_CONFIGS = {
    "scared": (ScaredDataModule, 256, 320, 12, 4, (0,)),
    "c3vd": (C3VDDataModule, 256, 320, 12, 4, (0,)),
    "hamlyn": (HamlynDataModule, 256, 320, 12, 4, (0,)),
    "folder": (FolderDataModule, 256, 320, 12, 2, (0,)),
    "synthetic": (SyntheticDataModule, 128, 160, 8, 0, None),
}


def _data_config(name: str, overrides: list[str] = ()):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[f"data={name}", *overrides])
    return cfg.data


@pytest.mark.parametrize("name", DATA_CONFIGS)
def test_data_config_builds_its_datamodule_with_the_shared_values(name, tmp_path):
    cls, height, width, batch_size, num_workers, test_frame_ids = DATA_CONFIGS[name]
    overrides = ["data.path=/nonexistent/clip.mp4"] if name == "folder" else []
    if name == "synthetic":
        overrides.append(f"data.cache_dir={tmp_path}")
    dm = instantiate(_data_config(name, overrides), _convert_="partial")
    assert type(dm) is cls
    assert (dm.height, dm.width, dm.batch_size, dm.num_workers) == (
        height,
        width,
        batch_size,
        num_workers,
    )
    assert dm.eval_batch_size == batch_size
    assert dm.frame_ids == (0, -1, 1) and dm.num_scales == 4 and dm.augment is True
    if test_frame_ids is not None:
        assert dm.test_frame_ids == test_frame_ids


def test_a_shared_key_is_overridden_like_any_other():
    data = _data_config("scared", ["data.height=128", "data.eval_batch_size=1"])
    assert data.height == 128 and data.eval_batch_size == 1 and data.width == 320


@pytest.mark.parametrize(("name", "max_depth"), [("scared", 150.0), ("c3vd", 100.0)])
def test_the_gt_depth_range_is_the_data_configs_and_validation_reads_it(name, max_depth):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[f"data={name}"])
    assert (cfg.data.min_depth, cfg.data.max_depth) == (1e-3, max_depth)
    metric = cfg.callbacks.depth_metrics
    assert (metric.min_depth, metric.max_depth) == (1e-3, max_depth)
    # the network's disp_to_depth range is another quantity, the model's
    assert (cfg.model.min_depth, cfg.model.max_depth) == (0.1, 150.0)


def test_a_datamodule_stores_the_depth_range_and_refuses_an_empty_one(tmp_path):
    data = _data_config("synthetic", [f"data.cache_dir={tmp_path}", "data.max_depth=80"])
    dm = instantiate(data, _convert_="partial")
    assert (dm.min_depth, dm.max_depth) == (1e-3, 80.0)
    with pytest.raises(InstantiationException, match="need 0 <= min_depth < max_depth"):
        instantiate(data, max_depth=1e-3, _convert_="partial")
