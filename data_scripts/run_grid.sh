#!/usr/bin/env bash
# Every method for one (task, seed), one cell at a time: a one-line sweep (data_scripts/sweep.py).
#   data_scripts/run_grid.sh TASK SEED [PRESET] [extra reproduce.py run arguments, e.g. --offline random]
# Each result file records its own reproduce.py command; events go to results/sweeps/grid_<task>_<seed>.jsonl.
set -euo pipefail
task=$1; seed=$2; preset=${3:-cpu}; shift $(( $# < 3 ? $# : 3 ))
cd "$(dirname "$0")/.."
exec "${PY:-.venv/bin/python}" data_scripts/sweep.py --preset "$preset" --tasks "$task" --seeds "$seed" \
  --methods ${METHODS:-milo milo_no_penalty bc_expert bc_offline_expert valuedice} --workers 1 \
  --name "grid_${task}_${seed}" --flags "$@"
