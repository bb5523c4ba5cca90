#!/usr/bin/env bash
# The pipeline on the bundled sim as the individual commands, stage by stage, at a size that runs
# in minutes on two cores: capture (with a calibration session), calibrate, flow, masks, tracks,
# shards, a short training run and its evaluation. `njf demo` runs the same stages (plus pictures
# and closed-loop control) in one command and writes an HTML report; this script shows the
# commands one by one, for reading or adapting (docs/demo.md).
#   bash scripts/pipeline.sh [DATASET_DIR] [ROBOT]
set -euo pipefail
cd "$(dirname "$0")/.."
data=${1:-runs/poppy}
robot=${2:-poppy-arm}
njf=.venv/bin/njf

$njf capture sim "$data" --robot "$robot" --episodes 3 --steps 10 --calibration-views 10 --workers 2
$njf calibrate "$data" --workers 2
$njf eval-calibration "$data"
$njf extract-flow "$data" --workers 2
$njf segment "$data" --workers 2
$njf track "$data" --workers 2
$njf eval-motion "$data"
$njf shard "$data" --test-fraction 0.34
$njf train "$data" --out "$data/run" --steps 200
$njf eval-depth-flow "$data/run" --views input --max-samples 1
$njf status "$data"
