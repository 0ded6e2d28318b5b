#!/bin/bash
# Session 3, last-budget GPU call: the three unmeasured figures (matching 1024x8192, meta-NML
# predict precisions and Q rows, point-maze profile), each under its own time limit.
source .whl/install.sh
P=/tmp/prof
run() {  # name timeout_s command...
  local name=$1 t=$2; shift 2
  echo "=== $name: $* ($(date +%T))" | tee -a "$OUT/$name.log"
  timeout "$t" "$@" 2>&1 | grep -v "Failed to import warp" | tee -a "$OUT/$name.log" | tail -n 40
  echo "=== $name rc=${PIPESTATUS[0]} ($(date +%T))" | tee -a "$OUT/$name.log"
}
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$OUT/card.txt"
run matching 60 python -m experiments.bench_matching --sizes 200x2000,1024x8192 --vmap 32 \
  --repeats 10 --methods auction --profile $P/match --csv "$OUT/matching.csv"
run cnml 80 python experiments/bench_cnml.py --queries 2600,10000,100000 --impls fast-dense \
  --precisions highest,TF32_TF32_F32_X3,BF16_BF16_F32_X3 --no-train --torch-loop-max-q 0 \
  --torch-vmap-max-q 2600 --repeats 5 --csv "$OUT/cnml.csv"
run envs_point 40 python -m experiments.bench_envs --envs PointUMaze --batch 131072 --steps 300 \
  --raw --repeats 2 --profile $P/envs --csv "$OUT/envs_point.csv"
