#!/usr/bin/env bash
# Issue 14's check before any table: FINE (the faithful defaults: l_t from the detector at
# every observation, identity InfoNCE target, gradient balance, post-divergence negatives) vs
# the plain baseline at D100 and D70, seed 0, on the single-room variant, evaluated on
# val_seen ONLY (no val_unseen number is made here). Resumable: rerun to continue.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
DATA=${DATA:-data/one_room}
OUT=${OUT:-runs/pilot_faithful_fine}
.venv/bin/python -c "from finevln.pipeline import ensure_pipeline; ensure_pipeline('$DATA', workers=2, preset='one_room')"
run() {  # name, budget, overrides...
  local name=$1 budget=$2; shift 2
  .venv/bin/finevln train experiments/base_discrete_one_room.yaml data.root=$DATA data.budget=$budget \
      train.seed=0 train.progress=false output_dir=$OUT/$name "$@" > $OUT/$name.log 2>&1
  .venv/bin/finevln eval $OUT/$name --data $DATA --split val_seen --workers 1 --no-progress \
      --out $OUT/${name}_eval_val_seen >> $OUT/$name.log 2>&1
}
mkdir -p $OUT
# BUDGETS="D70" runs one pair only (the D100 pair and the D70 pair were run in different sessions,
# at different commits: README.md says which).
BUDGETS=${BUDGETS:-"D100 D70"}
for b in $BUDGETS; do
  run baseline_$b $b fine.enabled=false &
  run fine_$b $b fine.enabled=true &
  wait
done
for b in $BUDGETS; do
  for r in baseline_$b fine_$b; do
    echo "$r $(cat $OUT/${r}_eval_val_seen/metrics.json)"
  done
done
