# Sourced by the table scripts. Environment:
#   SEEDS   seeds of every row, comma-separated (default 0,1,2)
#   RUNS    where the tables' runs go (default runs/tables)
#   EXTRA   overrides added to every training run, e.g. EXTRA="hydra/launcher=slurm"
#   PYTHON  interpreter (default python)
set -euo pipefail
SEEDS=${SEEDS:-0,1,2}
RUNS=${RUNS:-runs/tables}
EXTRA=${EXTRA:-}
PYTHON=${PYTHON:-python}

need() {  # need VAR: stop with a message when the dataset root is not set
  if [ -z "${!1:-}" ]; then
    echo "set $1 to the dataset folder, e.g. $1=/data/${1%_ROOT} bash $0" >&2
    exit 2
  fi
}

# train OUT DATA ROOT OVERRIDES...: every seed of one row as a multirun; run folders are
# OUT/<overrides>/seed=N (paths with = and , are quoted for Hydra)
train() {
  local out=$1 data=$2 root=$3
  shift 3
  # shellcheck disable=SC2086
  "$PYTHON" -m endosfm3d.train -m "$@" data="$data" "data.root='$root'" seed="$SEEDS" \
    "hydra.sweep.dir='$out'" $EXTRA
}

# evaluate OUT DATA ROOT: the test protocol of DATA for the best checkpoint of every run under
# OUT that has none yet; results in <run>/eval_DATA/metrics.json
evaluate() {
  local out=$1 data=$2 root=$3 run ckpt
  while IFS= read -r run; do
    [ -f "$run/eval_$data/metrics.json" ] && continue
    ckpt=$(ls "$run"/checkpoints/best-*.ckpt | tail -n 1)
    "$PYTHON" -m endosfm3d.eval "ckpt_path='$ckpt'" data="$data" "data.root='$root'" \
      "hydra.run.dir='$run/eval_$data'"
  done < <(find "$out" -type d -name checkpoints -exec dirname {} \; | sort)
}

# table OUT DATA COLUMNS ORDER: the paper's layout from the eval files of DATA
table() {
  "$PYTHON" -m endosfm3d.table "$1" --pattern "**/eval_$2/metrics.json" --columns "$3" \
    --order "$4" --out "$1/table_$3"
}
