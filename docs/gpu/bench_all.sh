#!/bin/bash
# Every benchmark with a bar on one GPU (about 510 s), most important first, each under its own
# time limit, profiles printed. From the repository root, with the package installed for the GPU
# (README, "GPU"):  bash docs/gpu/bench_all.sh
# Output: $OUT/bench.log (all output, default OUT=runs/gpu) and $OUT/csv.tgz, re-packed after
# each step (a step killed at its limit loses nothing written before it). Profiles and CSVs are
# written under $WORK (default: a fresh temporary directory).
# Output of a run on one H200: docs/gpu/logs/h200_bench_all.log.
OUT="${OUT:-runs/gpu}"
mkdir -p "$OUT"
[ -f .whl/install.sh ] && source .whl/install.sh  # optional: locally staged wheels
WORK="${WORK:-$(mktemp -d)}"
P=$WORK/prof R=$WORK/res
mkdir -p $R
run() {  # name timeout_s command...
  local name=$1 t=$2; shift 2
  echo "=== $name: $* ($(date +%T))" | tee -a "$OUT/bench.log"
  timeout "$t" "$@" 2>&1 | grep -v "Failed to import warp" | tee -a "$OUT/bench.log" | tail -n 60
  echo "=== $name rc=${PIPESTATUS[0]} ($(date +%T))" | tee -a "$OUT/bench.log"
  tar -czf "$OUT/csv.tgz" -C $R .
}
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv | tee -a "$OUT/bench.log"
run matching 90 python -m experiments.bench_matching --sizes 200x2000,1024x8192 --vmap 32 \
  --repeats 10 --methods auction,scipy --profile $P/match --csv "$R/matching.csv"
run cnml 130 python experiments/bench_cnml.py --queries 2600,10000,100000 --impls naive,fast-dense \
  --precisions highest,TF32_TF32_F32_X3,BF16_BF16_F32_X3 --naive-max-q 2600 --no-train \
  --repeats 5 --csv "$R/cnml.csv"
run envs_point 50 python -m experiments.bench_envs --envs PointUMaze --batch 131072 --steps 500 \
  --raw --profile $P/envs --csv "$R/envs_point.csv"
run learners 75 python -m experiments.bench_learners --seeds 1,16 --dtype float32,bfloat16 \
  --variants block --no-f --steps 1000 --profile $P/learn --csv "$R/learners.csv"
run envs_ant_sawyer 75 python -m experiments.bench_envs --envs AntUMaze,SawyerPegPush --batch 32768 \
  --steps 50 --raw --profile $P/envs --csv "$R/envs_ant_sawyer.csv"
run matching_unroll 40 python -m experiments.bench_matching --sizes 200x2000 --vmap 32 \
  --repeats 10 --methods auction --opts '{"auction": {"sparse": 0, "unroll": 4}}' \
  --csv "$R/matching_unroll.csv"
# the previous solver setting (4 / 8), next to the default row above
run envs_point_iter4 30 python -m experiments.bench_envs --envs PointUMaze --batch 131072 --steps 500 \
  --set solver_iterations=4 --set ls_iterations=8 --csv "$R/envs_point_iter4.csv"
# Each lax.while_loop trip costs a device-to-host copy of its predicate; CUDA-graph conditional
# nodes keep the auction's loops on the device.
CMDBUF="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
run matching_cmdbuf 40 env XLA_FLAGS="$XLA_FLAGS $CMDBUF" python -m experiments.bench_matching \
  --sizes 200x2000 --vmap 32 --repeats 10 --methods auction --csv "$R/matching_cmdbuf.csv"
run envs_ant_dt 35 python -m experiments.bench_envs --envs AntUMaze --batch 32768 --steps 50 \
  --set timestep=0.01 --set frame_skip=5 --csv "$R/envs_ant_dt.csv"
