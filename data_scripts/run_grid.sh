#!/usr/bin/env bash
# Every method for one (task, seed), one core: the MILO variants share the seed's cached ensemble.
#   data_scripts/run_grid.sh TASK SEED [PRESET] [extra reproduce.py run arguments, e.g. --offline random]
# Each result file records its own command; logs go to results/TASK/scratch/.
set -euo pipefail
task=$1; seed=$2; preset=${3:-cpu}; shift $(( $# < 3 ? $# : 3 ))
methods=${METHODS:-"milo milo_no_penalty bc_expert bc_offline_expert valuedice"}
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
mkdir -p "results/$task/scratch"
for m in $methods; do
  OMP_NUM_THREADS=1 $PY data_scripts/reproduce.py run --task "$task" --method "$m" --seed "$seed" \
    --preset "$preset" --threads 1 --no-progress "$@" >> "results/$task/scratch/grid_${preset}_seed${seed}.log" 2>&1
done
