#!/bin/bash
# The held-out results of docs/results/sessions/README.md, from a fresh clone (docs/design.md §9.6):
#   bash docs/results/sessions/run.sh [EVFLEET]      (EVFLEET: the command, default `.venv/bin/evfleet`)
# Trains evfleet's learner on replays of the bundled Caltech ACN sessions and evaluates every policy on
# held-out weeks. Models go to out/sessions-models/ (not committed); tables, JSON and plots here.
set -euo pipefail
cd "$(dirname "$0")/../../.."
EVFLEET=${1:-.venv/bin/evfleet}
F=common/model/data/acn_caltech_2020-02-01_2020-05-31.csv.gz
W=examples/workplace_sessions.toml
M=out/sessions-models
R=docs/results/sessions
mkdir -p "$M"
run() {  # name, then the evaluate arguments; keeps results.md / results.json / sessions_week.png as NAME.*
  local name=$1; shift
  $EVFLEET evaluate --sessions $F "$@" --out "$M/eval_$name" > "$M/eval_$name.log"
  cp "$M/eval_$name/results.md" "$R/$name.md"
  cp "$M/eval_$name/results.json" "$R/$name.json"
  cp "$M/eval_$name/sessions_week.png" "$R/${name}_week.png"
}
for c in load pv; do
  # The issue's split: train February–April, test on two May weeks (after the March 2020 lockdown: 3–4 sessions a week).
  $EVFLEET train --case $c --sessions $F --start 2020-02-01 --days 90 --out "$M/train_${c}_febapr" > "$M/train_${c}_febapr.log"
  # Before the lockdown: train February, test on the first week of March (Mar 2–7 after the warm-up day Mar 1).
  $EVFLEET train --case $c --sessions $F --start 2020-02-01 --days 29 --out "$M/train_${c}_feb" > "$M/train_${c}_feb.log"
  run "${c}_may04" --case $c --start 2020-05-03 --days 7 --model "$M/train_${c}_febapr/model.npz"
  run "${c}_may18" --case $c --start 2020-05-17 --days 7 --model "$M/train_${c}_febapr/model.npz"
  run "${c}_mar02" --case $c --start 2020-03-01 --days 6 --model "$M/train_${c}_feb/model.npz"
  cp "$M/train_${c}_feb/training_log.csv" "$R/train_${c}_feb_log.csv"
  cp "$M/train_${c}_febapr/training_log.csv" "$R/train_${c}_febapr_log.csv"
done
# The load case on a workplace's purchased curve (the paper's buys 40% of the energy at night).
$EVFLEET train --case load --config $W --sessions $F --start 2020-02-01 --days 29 --out "$M/train_loadw_feb" > "$M/train_loadw_feb.log"
run loadw_mar02 --case load --config $W --start 2020-03-01 --days 6 --model "$M/train_loadw_feb/model.npz"
cp "$M/train_loadw_feb/training_log.csv" "$R/train_loadw_feb_log.csv"
echo "wrote $R"
