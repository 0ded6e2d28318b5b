#!/bin/bash
# Session 3, GPU call A2: point-maze solver ablation, SAC f32/bf16, Ant and Sawyer (profiled).
source .whl/install.sh
P=/tmp/prof
run() {  # name timeout_s command...
  local name=$1 t=$2; shift 2
  echo "=== $name: $* ($(date +%T))" | tee -a "$OUT/$name.log"
  timeout "$t" "$@" 2>&1 | grep -v "Failed to import warp" | tee -a "$OUT/$name.log" | tail -n 60
  echo "=== $name rc=${PIPESTATUS[0]} ($(date +%T))" | tee -a "$OUT/$name.log"
}
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv | tee "$OUT/card.txt"
run learners 85 python -m experiments.bench_learners --seeds 1,16 --dtype float32,bfloat16 \
  --variants block --no-f --steps 1000 --profile $P/learn --csv "$OUT/learners.csv"
run envs_ant_sawyer 90 python -m experiments.bench_envs --envs AntUMaze,SawyerPegPush --batch 32768 \
  --steps 50 --raw --profile $P/envs --csv "$OUT/envs_ant_sawyer.csv"
run envs_point_iter2 30 python -m experiments.bench_envs --envs PointUMaze --batch 131072 --steps 500 \
  --set solver_iterations=2 --set ls_iterations=4 --csv "$OUT/envs_point_iter2.csv"
