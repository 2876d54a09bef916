#!/usr/bin/env bash
# Issue 15's recipe search: the plain baseline (fine.enabled=false) on the DEFAULT houses,
# seed 0, evaluated on val_seen ONLY (no val_unseen number is made here), with the
# instruction-swap reliance and the linear grounding probe of scripts/diagnose_policy.py for
# every run. Resumable: rerun to continue (finished trainings and evaluations are reused).
#   bash results/recipe_search/run.sh            # all stages
#   STAGE=pretrain bash results/recipe_search/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
DATA=${DATA:-data/embedded}
OUT=${OUT:-runs/recipe_search}
CFG=experiments/base_discrete.yaml
PRE="grounding.pretrain=true"
CO="grounding.cotrain_weight=0.5 grounding.cotrain_batch=32"
mkdir -p $OUT
run() {  # name, overrides...
  local name=$1; shift
  if [ ! -f $OUT/${name}_eval_val_seen/metrics.json ]; then
    .venv/bin/finevln train $CFG data.root=$DATA fine.enabled=false train.seed=0 train.progress=false \
        output_dir=$OUT/$name "$@" > $OUT/$name.log 2>&1
    .venv/bin/finevln eval $OUT/$name --data $DATA --split val_seen --workers 1 --no-progress \
        --out $OUT/${name}_eval_val_seen >> $OUT/$name.log 2>&1
  fi
  if [ ! -f $OUT/${name}_diagnose.md ]; then
    .venv/bin/python scripts/diagnose_policy.py $OUT/$name --samples 1000 --eval-dir $OUT/${name}_eval_val_seen \
        --floor-split val_seen --probe ${PAIRS:-} > $OUT/${name}_diagnose.md.tmp && mv $OUT/${name}_diagnose.md.tmp $OUT/${name}_diagnose.md
  fi
}
stage=${STAGE:-all}
if [ $stage = all ] || [ $stage = pretrain ]; then
  .venv/bin/finevln pretrain-vlm $CFG data.root=$DATA $PRE --no-progress > $OUT/pretrain.log 2>&1 &
  run floor_D100 data.budget=D100 &
  wait
fi
if [ $stage = all ] || [ $stage = one_epoch ]; then
  run pre_co_D100 data.budget=D100 $PRE $CO &
  run ctx_D100 data.budget=D100 backbone.vlm.text_embedding=minilm_contextual &
  wait
fi
if [ $stage = all ] || [ $stage = longer ]; then
  run pre_co_e2_D100 data.budget=D100 $PRE $CO train.epochs=2 &
  (run pre_co_e2_D30 data.budget=D30 $PRE $CO train.epochs=2; run floor_e2_D100 data.budget=D100 train.epochs=2) &
  wait
fi
if [ $stage = all ] || [ $stage = init_std ]; then
  # the language model initialised with std 0.1 instead of transformers' 0.02 (docs/grounding.md,
  # "What held exist / where back"): its own pretraining (a new cache key), then the same
  # one-epoch recipe as pre_co_D100
  run pre_co_i10_D100 data.budget=D100 $PRE $CO backbone.vlm.init_std=0.1
fi
if [ $stage = shared_start ]; then
  # counterfactual instruction pairs (docs/benchmark.md, "Counterfactual instructions"): the same
  # houses with the training episodes in pairs that share start position and heading and go to
  # different goals, so that where their expert actions part only the instruction says where to go.
  # val_seen / val_unseen are byte-identical to data/embedded's; the houses (so the vision tower,
  # the grounding bank and the pretrained VLM, which are keyed by the houses) are shared with it:
  #   python -c "from finevln.pipeline import ensure_pipeline; ensure_pipeline('data/shared2', generate_overrides=['shared_start=2'], workers=1)"
  #   (after generating, cp -al data/embedded/{vision_tower,grounding_bank,pretrained_vlm} data/shared2/ to reuse them)
  # --pairs: the policy on the training frames where a pair's expert actions part (same view
  # and history, so only the instruction decides); FINE on the same data for comparison
  DATA=${SHARED_DATA:-data/shared2} PAIRS=--pairs run pre_co_ss2_D100 data.budget=D100 $PRE $CO
  DATA=${SHARED_DATA:-data/shared2} PAIRS=--pairs run pre_co_ss2_fine_D100 data.budget=D100 $PRE $CO fine.enabled=true
fi
if [ $stage = exist_where ]; then
  # grounding pretraining and co-training on exist + where only (the pilot's two types): every
  # other type shares the batch and stops exist from being learnt (docs/grounding.md, "What held
  # exist / where back"); its own pretraining (a new cache key) and question bank
  run pre_co_ew_D100 data.budget=D100 $PRE $CO "grounding.question_types=[exist,where]"
fi
