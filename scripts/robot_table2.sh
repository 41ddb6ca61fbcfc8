#!/usr/bin/env bash
# The paper's robot protocol in the simulated tabletop (Table II analogue), for every model:
# pretrain on human demonstrations (the embedded synthetic dataset), finetune the decoder on
# scripted robot demonstrations, export, and run planner trials on both tasks.
#   OUT=runs/table2 EPOCHS=2 STEPS=60 TRIALS=10 bash scripts/robot_table2.sh
# TRAIN_ARGS: extra options of the pretraining `taskgraph train` (e.g. "--successor-prior");
# the finetune starts from that checkpoint and keeps its model config.
set -euo pipefail
OUT=${OUT:-runs/table2}
EPOCHS=${EPOCHS:-2}
STEPS=${STEPS-60}         # steps per epoch cap (set and empty, STEPS=: full epochs)
TRIALS=${TRIALS:-10}
MODELS=${MODELS-"mpnn dreher lagamtzis transformer decoder_only"}  # MODELS="": data and experts only
BIN=${BIN:-.venv/bin}
read -r -a train_args <<< "${TRAIN_ARGS-}"
cap=(); [ -n "$STEPS" ] && cap=(--max-steps "$STEPS")

$BIN/bimacs synth "$OUT/human_release" --subjects 3 --takes 4
$BIN/bimacs ingest "$OUT/human_release" --out "$OUT/human" --name synth
$BIN/bimacs build-graphs "$OUT/human" --out "$OUT/human_shards"
$BIN/taskgraph robot-demos --task cooking,clear_up --n 15 --out "$OUT/robot_release"
$BIN/bimacs ingest "$OUT/robot_release" --out "$OUT/robot" --name robot
$BIN/bimacs build-graphs "$OUT/robot" --out "$OUT/robot_shards"
$BIN/taskgraph promps --task cooking,clear_up --demos 15 --seed 1 --out "$OUT/promps.json"
for m in $MODELS; do
  $BIN/taskgraph train --shards "$OUT/human_shards" --out "$OUT/pre/$m" --model "$m" \
    --epochs "$EPOCHS" "${cap[@]}" "${train_args[@]}"
  $BIN/taskgraph finetune --checkpoint "$OUT/pre/$m/final" --shards "$OUT/robot_shards" \
    --out "$OUT/ft/$m" --no-protocol --epochs "$EPOCHS" "${cap[@]}"
  $BIN/taskgraph export --checkpoint "$OUT/ft/$m/final" --out "$OUT/bundles/$m"
  for task in cooking clear_up; do
    $BIN/taskgraph plan-eval --checkpoint "$OUT/bundles/$m" --task "$task" --trials "$TRIALS" \
      --library "$OUT/promps.json" --out "$OUT/eval/$m/$task" --seed 7
  done
done
for policy in expert expert_promp; do
  for task in cooking clear_up; do
    $BIN/taskgraph plan-eval --policy "$policy" --task "$task" --trials "$TRIALS" \
      --library "$OUT/promps.json" --out "$OUT/eval/$policy/$task" --seed 7
  done
done
$BIN/taskgraph collect-eval "$OUT/eval"
