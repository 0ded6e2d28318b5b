#!/bin/bash
# AntUMaze on MuJoCo Warp against MJX-JAX on the same card (issue #4), from the repository root,
# with the `warp` extra installed (pip install -c constraints.txt -e ".[warp]"):
#   bash docs/gpu/warp_bench.sh       (output: $OUT/warp_bench.log, default OUT=runs/gpu)
# naconmax is the contact pool of the whole batch (8 per env: at most 4 contacts were ever
# active at once in 48 native wall-bashing episodes); the JAX rows keep their 8 fixed contact
# slots. Preset "warp" keeps the reference's 100 / 50 solver iterations (Warp stops each env at
# convergence; 4 / 8 drifts from the reference gait on the CPU); one row has 4 / 8. Most
# important first. Output of a run on one H100: docs/gpu/logs/h100_ant_warp_sawyer.log.
OUT="${OUT:-runs/gpu}"
mkdir -p "$OUT"
WORK="${WORK:-$(mktemp -d)}"  # CSVs and profiles
python3 -c "import warp as wp; wp.init(); print('warp devices', wp.get_devices())" 2>&1 | tail -1
(
nvidia-smi --query-gpu=name,memory.total --format=csv
A="--envs AntUMaze --steps 50"
W="$A --batch 32768 --set preset=warp --set naconmax=262144"
python -m experiments.bench_envs $A --batch 32768 --csv $WORK/w0.csv
python -m experiments.bench_envs $W --raw --csv $WORK/w1.csv
python -m experiments.bench_envs $W --set solver_iterations=4 --set ls_iterations=8 --csv $WORK/w2.csv
python -m experiments.bench_envs $A --batch 4096 --set preset=warp --set naconmax=32768 --csv $WORK/w3.csv
python -m experiments.bench_envs $W --set preset=official --set impl=warp --set njmax=128 --csv $WORK/w4.csv  # reference physics
python -m experiments.bench_envs $W --profile $WORK/prof_warp --steps 20 --repeats 1 --csv $WORK/w5.csv
python -m experiments.bench_envs $W --set timestep=0.0071428571 --set frame_skip=7 --csv $WORK/w6.csv
) 2>&1 | grep -v "^Module \|iterations limit reached\|To disable the print" | tee "$OUT/warp_bench.log"
