PYTHON ?= python
DATASET ?= synthetic
CKPT ?=
SWEEP_DIR ?=
DIR ?=

.PHONY: help install train eval sweep table bench-synthetic view doc-images test test-full lint \
	format clean
.DEFAULT_GOAL := help

help:  ## list the targets with what they do (the default target)
	@awk 'BEGIN {FS = ":.*## "} /^[a-z][a-z-]*:.*## / {printf "  %-16s %s\n", $$1, $$2}' \
		$(MAKEFILE_LIST)

install:  ## editable install with the dev tools
	$(PYTHON) -m pip install -e ".[dev]"

train:  ## the quick-start job: train on built-in synthetic data, print AbsRel before/after
	$(PYTHON) -m endosfm3d.train +experiment=quickstart

eval:  ## full test protocol of DATASET for checkpoint CKPT, e.g. make eval DATASET=c3vd CKPT=... ARGS=data.root=...
	$(PYTHON) -m endosfm3d.eval data=$(DATASET) ckpt_path=$(CKPT) $(ARGS)

sweep:  ## the paper's ablation (2x2x2 x 3 seeds) as one multirun, e.g. make sweep ARGS="data.root=/data/SCARED hydra/launcher=slurm"
	$(PYTHON) -m endosfm3d.train -m +sweep=ablation $(ARGS)

table:  ## paper-layout table of a sweep folder: make table SWEEP_DIR=runs/train/multirun_...
	$(PYTHON) -m endosfm3d.table $(SWEEP_DIR) $(ARGS)

bench-synthetic:  ## synthetic self-calibration benchmark (6 rows x 3 seeds at 128x160, many CPU hours; QUICK=1: 64x80, seed 0, 23 min here) -> runs/synthetic_bench
	PYTHON=$(PYTHON) bash experiments/synthetic_bench.sh $(ARGS)

view:  ## browser viewer of a reconstruction or training run: make view DIR=recon/ [ARGS="--port 8081"]
	$(PYTHON) -m endosfm3d.view $(DIR) $(ARGS)

doc-images:  ## regenerate the README's pictures in docs/images (viewer screenshot, panels, preview)
	ENDOSFM3D_DOC_IMAGES=docs/images $(PYTHON) -m pytest -q tests/viewer/test_browser.py \
		tests/test_images_callback.py -k "viewer_loads or a_run_with"

test:  ## default suite (CPU, < 15 min on 2 cores)
	$(PYTHON) -m pytest -q

test-full:  ## everything, slow tests included
	$(PYTHON) -m pytest -q -m "slow or not slow"

lint:  ## ruff format --check and ruff check on src, tests and experiments (pre-commit runs the same)
	$(PYTHON) -m ruff format --check src tests experiments
	$(PYTHON) -m ruff check src tests experiments

format:  ## ruff format, then ruff check --fix, on src, tests and experiments
	$(PYTHON) -m ruff format src tests experiments
	$(PYTHON) -m ruff check --fix src tests experiments

clean:  ## remove run folders, logs and caches (runs/ included)
	rm -rf runs outputs multirun lightning_logs wandb .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
