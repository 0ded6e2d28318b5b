#!/bin/bash
# The sweep-throughput table of docs/RESULTS.md ("Sweeps and throughput") on one card, from the
# repository root:
#   bash docs/gpu/throughput.sh     # the two benchmarks, then starts the 16-member sweep
#   bash docs/gpu/throughput.sh     # again with the same WORK: watches the sweep until it ends
# 1. experiments.bench_trainer at 1 and 16 members: PointUMaze, official preset (one SAC update
#    per env step, full-size networks), 4 episodes per round with a proposal every 5 rounds
#    (every 20 episodes, as the reference), the evaluations inside the collects, 255-point
#    outer sets; SAC in bfloat16, then in float32. XLA's default command buffers: with while
#    loops and conditionals in CUDA graphs as well, the 1-member benchmark did not finish its
#    first piece (propose) within 330 s on an H200, in either precision; with the default ones
#    every piece compiled in 4-20 s on an H100 (docs/gpu/logs/h100_throughput.log).
# 2. The real sweep: the bfloat16 setting, 16 members to 300k env steps each, as one detached
#    process (docs/gpu/maze_repro.sh with SEEDS=16 and DETACH), loops in CUDA graphs (the
#    setting of every sweep in docs/RESULTS.md).
# BENCH (default 280) caps each benchmark's seconds, END (default 585) the invocation, DETACH
# (default 900) the sweep's whole run; PROFILE=1 traces each piece once more (`--profile`; its
# table of where the device time goes is printed into the benchmark's log). Output under $OUT
# (default runs/gpu): card.txt, bench_bf16.{log,csv}, bench_fp32.{log,csv}, the sweep's logs.tgz and
# sw.tgz (maze_repro.sh). The roofline of the benchmarked pieces needs no GPU:
#   python -m experiments.roofline --seeds 1,16 --preset official --times bench_bf16.csv \
#     --set sac_dtype=bfloat16 plus the --set options of SETTING below
OUT="${OUT:-runs/gpu}"
WORK="${WORK:-runs/throughput}"
mkdir -p "$OUT" "$WORK"
[ -f .whl/install.sh ] && source .whl/install.sh  # optional: locally staged wheels
END=${END:-585} BENCH=${BENCH:-280}
SETTING="--set num_envs=4 --set goal_every_rounds=5 --set eval_with_collect=True
  --set buffer_capacity=1000000 --set cnml_outer_points=255"
B="python -m experiments.bench_trainer --env PointUMaze --preset official --seeds 1,16
  --steps 300000 --repeats 2 $SETTING"
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$OUT/card.txt"
if [ ! -f "$WORK/BENCHED" ]; then
  for dtype in bfloat16 float32; do
    tag=${dtype/bfloat16/bf16}; tag=${tag/float32/fp32}
    prof=""; [ -n "${PROFILE:-}" ] && prof="--profile $WORK/profile_$tag"
    timeout "$BENCH" $B --set sac_dtype=$dtype --csv "$OUT/bench_$tag.csv" $prof 2>&1 \
      | grep -v "Failed to import" > "$OUT/bench_$tag.log"
    echo "== bench, SAC in $dtype"
    # a benchmark that completes no member count would stall the next one the same way
    grep "^seeds=" "$OUT/bench_$tag.log" \
      || { echo "(no complete member count within $BENCH s; the rest skipped)"; break; }
  done
  touch "$WORK/BENCHED"
fi
GRAPHS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
XLA_FLAGS="$GRAPHS" SEEDS=16 WORK="$WORK" OUT="$OUT" DETACH="${DETACH:-900}" \
  END=$((END - SECONDS)) EXTRA="--compile-threads 8" \
  RUNS="PointUMaze:official:300000::--num-envs+4+--goal-every-rounds+5+--eval-with-collect+--sac-dtype+bfloat16" \
  bash docs/gpu/maze_repro.sh
