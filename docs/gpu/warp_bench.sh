#!/bin/bash
# Second GPU call of the MuJoCo Warp staging (source docs/gpu/warp_stage.sh first, in the same
# command): AntUMaze on MJX-Warp against MJX-JAX on the same card, issue #4. naconmax is the
# contact pool of the whole batch (8 per env: ≤ 4 contacts were ever active at once in 48
# native wall-bashing episodes); the JAX rows keep their 8 fixed contact slots. Preset "warp"
# keeps the reference's 100 / 50 solver iterations (Warp stops each env at convergence; 4 / 8
# drifts from the reference gait on the CPU); one row has 4 / 8. Most important first: the log
# comes back even if the call is cut.
python3 -c "import warp as wp; wp.init(); print('warp devices', wp.get_devices())" 2>&1 | tail -1
(
nvidia-smi --query-gpu=name,memory.total --format=csv
A="--envs AntUMaze --steps 50"
W="$A --batch 32768 --set preset=warp --set naconmax=262144"
python -m experiments.bench_envs $A --batch 32768 --csv /tmp/w0.csv
python -m experiments.bench_envs $W --raw --csv /tmp/w1.csv
python -m experiments.bench_envs $W --set solver_iterations=4 --set ls_iterations=8 --csv /tmp/w2.csv
python -m experiments.bench_envs $A --batch 4096 --set preset=warp --set naconmax=32768 --csv /tmp/w3.csv
python -m experiments.bench_envs $W --set preset=official --set impl=warp --set njmax=128 --csv /tmp/w4.csv  # reference physics
python -m experiments.bench_envs $W --profile /tmp/prof_warp --steps 20 --repeats 1 --csv /tmp/w5.csv
python -m experiments.bench_envs $W --set timestep=0.0071428571 --set frame_skip=7 --csv /tmp/w6.csv
) 2>&1 | grep -v "^Module \|iterations limit reached\|To disable the print" | tee "$OUT/warp_bench.log"
