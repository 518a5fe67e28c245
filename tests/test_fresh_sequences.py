"""Training on fresh synthetic sequences every epoch (data.fresh_train_sequences) renders new
training videos per epoch and still resumes exactly from an epoch-end checkpoint."""

from pathlib import Path

import pytest
from config_helpers import compose_train
from test_resume import _resume_matches_uninterrupted

from endosfm3d.train import train

FRESH = ["data.fresh_train_sequences=true", "+trainer.reload_dataloaders_every_n_epochs=1"]


def _rendered(cache: Path) -> int:
    return sum(1 for p in cache.iterdir() if (p / "meta.json").is_file())


def test_a_run_on_fresh_sequences_resumes_exactly(tmp_path):
    _resume_matches_uninterrupted(tmp_path, ["model/depth=da2_tiny", *FRESH], optimizers_per_step=1)
    # two epochs of two training sequences each, one validation and one test sequence
    assert _rendered(tmp_path / "a" / "cache") == 2 * 2 + 1 + 1


def test_fresh_sequences_without_a_loader_per_epoch_are_refused(tmp_path):
    cfg = compose_train(
        ["model/depth=da2_tiny", "data.fresh_train_sequences=true", "trainer.max_epochs=1"],
        tmp_path,
    )
    with pytest.raises(ValueError, match="reload_dataloaders_every_n_epochs=1"):
        train(cfg)
