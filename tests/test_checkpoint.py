"""A checkpoint is data, never code, and a file that is no checkpoint is named in the error:
the one loader of eval, reconstruct and training resume (endosfm3d.checkpoint)."""

import copy
import os
import subprocess
import sys
import zipfile

import pytest
import torch
from config_helpers import CONF_DIR, compose_train
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from omegaconf import OmegaConf, open_dict

from endosfm3d.checkpoint import CheckpointError, load_model, read_checkpoint
from endosfm3d.eval import evaluate
from endosfm3d.lit_module import CONFIG_KEY
from endosfm3d.train import resolve_ckpt_path, train

VALID = "a valid checkpoint is a .ckpt file written by `python -m endosfm3d.train`"


class Payload:
    """Pickles as a call that writes ``path``: what a malicious checkpoint would run."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (exec, (f"open({self.path!r}, 'w').write('ran')",))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A randomly initialised tiny model saved as eval / reconstruct read it."""
    folder = tmp_path_factory.mktemp("ckpt")
    cfg = compose_train([], folder)
    torch.manual_seed(0)
    model = instantiate(cfg.model, _convert_="partial")
    config = {key: OmegaConf.to_container(cfg[key], resolve=True) for key in ("model", "data")}
    checkpoint = {"state_dict": model.state_dict(), CONFIG_KEY: config}
    path = folder / "tiny.ckpt"
    torch.save(checkpoint, path)
    return path, checkpoint


def _eval_cfg(ckpt_path, out, overrides=()):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("eval", overrides=[f"ckpt_path={ckpt_path}", *overrides])
    with open_dict(cfg):
        cfg.paths.output_dir = str(out)
    return cfg


def test_pickled_code_is_refused_and_never_run(tmp_path, tiny):
    _, checkpoint = tiny
    sentinel = tmp_path / "ran.txt"
    evil = tmp_path / "evil.ckpt"
    torch.save({**checkpoint, "extra": Payload(sentinel)}, evil)
    # the payload is live: an unsafe load runs it
    torch.load(evil, weights_only=False)
    assert sentinel.read_text() == "ran"
    sentinel.unlink()

    message = r"refused checkpoint .*evil.ckpt: it holds Python objects.*never as code"
    with pytest.raises(CheckpointError, match=message):
        load_model(evil)
    with pytest.raises(CheckpointError, match=message):
        evaluate(_eval_cfg(evil, tmp_path / "eval"))
    with pytest.raises(CheckpointError, match=message):
        resolve_ckpt_path(str(evil), tmp_path)
    assert not sentinel.exists() and not (tmp_path / "eval").exists()


@pytest.mark.parametrize(
    ("key", "target"),
    [
        ("model", "builtins.open"),
        ("model.depth", "os.system"),
        # an endosfm3d path that reaches another module's function through an import
        ("model.depth", "endosfm3d.recon.pipeline.shutil.rmtree"),
        ("model.optimizer", "torch.optim.os.system"),
        ("model.pose", "endosfm3d.recon.pipeline.Path"),
    ],
)
def test_config_targets_outside_endosfm3d_are_refused_naming_key_and_target(
    tmp_path, tiny, key, target
):
    _, checkpoint = tiny
    sentinel = tmp_path / "opened.txt"
    checkpoint = copy.deepcopy(checkpoint)
    config = checkpoint[CONFIG_KEY]
    if key == "model":
        # plain data that would call open(sentinel, "w") when instantiated
        config["model"] = {"_target_": target, "file": str(sentinel), "mode": "w"}
    else:
        node = config
        for part in key.split("."):
            node = node[part]
        node["_target_"] = target
    path = tmp_path / "targets.ckpt"
    torch.save(checkpoint, path)
    with pytest.raises(CheckpointError, match=rf"targets.ckpt: refused {key}._target_='{target}'"):
        load_model(path)
    assert not sentinel.exists()


def test_the_data_config_of_a_checkpoint_is_checked_before_eval_instantiates_it(tmp_path, tiny):
    _, checkpoint = tiny
    checkpoint = copy.deepcopy(checkpoint)
    sentinel = tmp_path / "opened.txt"
    checkpoint[CONFIG_KEY]["data"] = {"_target_": "builtins.open", "file": str(sentinel)}
    path = tmp_path / "data.ckpt"
    torch.save(checkpoint, path)
    with pytest.raises(CheckpointError, match=r"data.ckpt: refused data._target_='builtins.open'"):
        evaluate(_eval_cfg(path, tmp_path / "eval"))
    assert not sentinel.exists() and not (tmp_path / "eval").exists()


def _not_checkpoints(folder, tiny_path):
    (folder / "a_folder.ckpt").mkdir()
    (folder / "random.ckpt").write_bytes(os.urandom(4096))
    (folder / "text.ckpt").write_text("model weights go here\n" * 10)
    (folder / "empty.ckpt").write_bytes(b"")
    data = tiny_path.read_bytes()
    (folder / "truncated.ckpt").write_bytes(data[: len(data) // 2])
    with zipfile.ZipFile(folder / "other_zip.ckpt", "w") as z:
        z.writestr("readme.txt", "not torch")
    torch.save([1, 2, 3], folder / "a_list.ckpt")
    torch.save({"state_dict": {}}, folder / "plain.ckpt")
    return {
        "a_folder.ckpt": "is a folder",
        "random.ckpt": "not a torch.save zip archive",
        "text.ckpt": "not a torch.save zip archive",
        "empty.ckpt": "not a torch.save zip archive",
        "truncated.ckpt": "cannot read checkpoint",
        "other_zip.ckpt": "cannot read checkpoint",
        "a_list.ckpt": "holds a list",
        "plain.ckpt": "is not an endosfm3d training checkpoint",
    }


def test_files_that_are_no_checkpoint_are_named_with_what_a_valid_one_is(tmp_path, tiny):
    path, _ = tiny
    for name, why in _not_checkpoints(tmp_path, path).items():
        for load in (load_model, lambda p: resolve_ckpt_path(str(p), tmp_path)):
            with pytest.raises(CheckpointError) as caught:
                load(tmp_path / name)
            message = str(caught.value)
            assert str(tmp_path / name) in message and why in message and VALID in message
    with pytest.raises(FileNotFoundError, match=r"checkpoint .*missing.ckpt does not exist"):
        read_checkpoint(tmp_path / "missing.ckpt")


def test_a_model_checkpoint_is_not_resumable(tmp_path, tiny):
    path, _ = tiny
    with pytest.raises(CheckpointError, match=r"tiny.ckpt is .*no 'epoch', 'global_step'"):
        resolve_ckpt_path(str(path), tmp_path)


def test_resume_checks_the_checkpoint_before_any_work(tmp_path):
    (tmp_path / "text.ckpt").write_text("hello")
    out = tmp_path / "run"
    with pytest.raises(CheckpointError, match="text.ckpt: it is not a torch.save zip archive"):
        train(compose_train([f"ckpt_path={tmp_path / 'text.ckpt'}"], out))
    # no validation pass, no data, no logs
    assert list(out.iterdir()) == []


# test_files_that_are_no_checkpoint_are_named_with_what_a_valid_one_is covers the message,
# a text file included, in process
@pytest.mark.slow
def test_eval_command_on_a_text_file_exits_non_zero_naming_it(tmp_path):
    (tmp_path / "notes.ckpt").write_text("not a checkpoint")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "endosfm3d.eval",
            f"ckpt_path={tmp_path / 'notes.ckpt'}",
            f"hydra.run.dir={tmp_path / 'run'}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode != 0
    assert f"{tmp_path / 'notes.ckpt'}: it is not a torch.save zip archive" in done.stderr
    assert not (tmp_path / "run" / "metrics.json").exists()
