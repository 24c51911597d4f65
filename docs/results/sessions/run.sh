#!/bin/bash
# The results of docs/results/sessions/README.md, from a fresh clone (docs/design.md §9.6, §9.7):
#   bash docs/results/sessions/run.sh [EVFLEET]      (EVFLEET: the command, default `.venv/bin/evfleet`)
# 1. Tunes the driver model's planning quantile on the summer 2019 Caltech file (tune_drivers.md/json; stay/: the
#    same on the day-ahead curve spread over each stay).
# 2. On the 2020 file (bundled; never tuned on): for each held-out week, trains evfleet's learner on every day of
#    the file before it (with the driver model, and on declared departures), evaluates every policy on the week
#    (one warm-up day, then the weekdays) on the day-ahead curve, and keeps results.md / results.json /
#    sessions_week.png as load_<week>.*; the PV case on the first week of March.
# 3. Summarises the weeks, paired, in summary.md / summary.json.
# Models go to out/sessions-models/ (not committed).
set -euo pipefail
cd "$(dirname "$0")/../../.."
EVFLEET=${1:-.venv/bin/evfleet}
PYTHON=${PYTHON:-.venv/bin/python}
F=common/model/data/acn_caltech_2020-02-01_2020-05-31.csv.gz
M=out/sessions-models
R=docs/results/sessions
mkdir -p "$M" "$R"
rm -f "$R"/*.md.tmp
# The same grid on the curve spread over each stay (the default before the metered one), for comparison, beside it.
mkdir -p "$R/stay"
$PYTHON benchmarks/tune_drivers.py --out "$R/stay" --fleet '{"sessions_profile": "stay"}' > "$M/tune_stay.log" &
stay=$!
trap 'kill $stay 2>/dev/null' INT TERM EXIT
$PYTHON benchmarks/tune_drivers.py --out "$R" > "$M/tune.log"
wait $stay
trap - INT TERM EXIT
week() {  # case, name, training days from Feb 1, evaluation start, reported days
  local case=$1 name=$2 days=$3 start=$4 report=$5
  $EVFLEET train --case "$case" --sessions $F --start 2020-02-01 --days "$days" --out "$M/train_${name}" \
    > "$M/train_${name}.log"
  $EVFLEET evaluate --case "$case" --sessions $F --start "$start" --days "$report" \
    --model "$M/train_${name}/model.npz" --out "$M/eval_${name}" > "$M/eval_${name}.log"
  cp "$M/eval_${name}/results.md" "$R/${name}.md"
  cp "$M/eval_${name}/results.json" "$R/${name}.json"
  cp "$M/eval_${name}/sessions_week.png" "$R/${name}_week.png"
  cp "$M/train_${name}/training_log.csv" "$R/train_${name}_log.csv"
}
# Before the March 2020 lockdown; the Sunday (or, for the week of the daylight-saving switch on Sunday March 8,
# the Monday) before each week is its warm-up day, and the learner trains on every day of the file before that.
week load load_feb17 15 2020-02-16 5
week load load_feb24 22 2020-02-23 5
week load load_mar02 29 2020-03-01 5
week load load_mar10 36 2020-03-09 4
week pv pv_mar02 29 2020-03-01 5
$PYTHON "$R/summarize.py" "$R"
echo "wrote $R"
