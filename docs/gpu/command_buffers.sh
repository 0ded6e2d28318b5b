#!/bin/bash
# Does capturing XLA's while loops in CUDA graphs shorten a training round? The same
# `experiments.bench_trainer` call twice on one card, first with XLA's default command
# buffers, then with while loops and conditionals added to them. The flag changes how kernels
# are launched, not which kernels run. From the repository root:
#   bash docs/gpu/command_buffers.sh                                   # PointUMaze, 1 and 16 members
#   ENV=SawyerPegPush SEEDS=5 STEPS=800000 bash docs/gpu/command_buffers.sh
# Each call gets half of END seconds (default 300). Output: $OUT/bench_<env>_{default,graphs}.log
# (default OUT=runs/gpu).
OUT="${OUT:-runs/gpu}"
mkdir -p "$OUT"
[ -f .whl/install.sh ] && source .whl/install.sh  # optional: locally staged wheels
ENV=${ENV:-PointUMaze} SEEDS=${SEEDS:-1,16} STEPS=${STEPS:-500000} END=${END:-300}
GRAPHS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
B="python -m experiments.bench_trainer --env $ENV --preset official --seeds $SEEDS --steps $STEPS
   --set cnml_outer_points=255 --set buffer_capacity=1000000 --repeats 2"
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$OUT/card.txt"
timeout $((END / 2)) $B 2>&1 | grep -v "Failed to import warp" > "$OUT/bench_${ENV}_default.log"
XLA_FLAGS="${XLA_FLAGS:-} $GRAPHS" timeout $((END - SECONDS)) $B 2>&1 \
  | grep -v "Failed to import warp" > "$OUT/bench_${ENV}_graphs.log"
for v in default graphs; do echo "== $v"; grep "^seeds=" "$OUT/bench_${ENV}_$v.log"; done
