#!/usr/bin/env bash
# Settings for the frozen protocol (issue 16) and issue 14's default-house pilot, chosen on
# val_seen ONLY: the recipe of issue 15's search (grounding pretraining + co-training), seed 0,
# default houses. FINE at D100 and D70 against the plain baseline (the D100 baseline is
# runs/recipe_search/pre_co_D100, same recipe and seed), and the InfoNCE temperature lambda
# (the paper gives no value) at 0.07 and 0.2 at D70. Every run is also diagnosed
# (scripts/diagnose_policy.py: instruction-swap reliance, teacher-forced accuracy on val_seen).
# Resumable: rerun to continue.   bash results/protocol_pilot/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
DATA=${DATA:-data/embedded}
OUT=${OUT:-runs/protocol_pilot}
CFG=experiments/base_discrete.yaml
RECIPE="grounding.pretrain=true grounding.cotrain_weight=0.5 grounding.cotrain_batch=32"
mkdir -p $OUT
run() {  # name, overrides...
  local name=$1; shift
  if [ ! -f $OUT/${name}_eval_val_seen/metrics.json ]; then
    .venv/bin/finevln train $CFG data.root=$DATA train.seed=0 train.progress=false $RECIPE \
        output_dir=$OUT/$name "$@" > $OUT/$name.log 2>&1
    .venv/bin/finevln eval $OUT/$name --data $DATA --split val_seen --workers 1 --no-progress \
        --out $OUT/${name}_eval_val_seen >> $OUT/$name.log 2>&1
  fi
  if [ ! -f $OUT/${name}_diagnose.md ]; then
    .venv/bin/python scripts/diagnose_policy.py $OUT/$name --samples 1000 --eval-dir $OUT/${name}_eval_val_seen \
        --floor-split val_seen > $OUT/${name}_diagnose.md.tmp && mv $OUT/${name}_diagnose.md.tmp $OUT/${name}_diagnose.md
  fi
}
(run fine_D100 data.budget=D100; run base_D70 data.budget=D70 fine.enabled=false) &
(run fine_D70 data.budget=D70; run fine_D70_t02 data.budget=D70 fine.temperature=0.2) &
wait
