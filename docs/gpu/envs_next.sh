#!/bin/bash
# Env settings still to time on a GPU (about 3 min; issue #4), from the repository root:
#   bash docs/gpu/envs_next.sh        (output: $OUT/envs_next.log, default OUT=runs/gpu)
# Rows: Ant and both Sawyer tasks at their defaults at 4,096 and 32,768 envs, and the Ant
# settings that pass tests/test_ant_maze.py on the CPU: 7 Euler substeps (native flip rates
# 3.9% / 1.6% against 3.1% / 0.8% at 8), alone and with 3 / 6 solver iterations. Settings that
# fail those tests, so are not timed: 4 contact slots (gait median 0.96 < 1.0), the CG solver
# (6 of 16 ants flip), 2 / 4 and 4 / 4 iterations. A setting is adopted only where it is faster.
# Measured so far (docs/RESULTS.md, "Environments"): Sawyer at 2 / 2 iterations, Ant at 3 / 6,
# PointUMaze with CG (docs/gpu/logs/h200_headline_sweeps.log); Sawyer at 4,096 and 32,768 envs
# on an H100 (docs/gpu/logs/h100_ant_warp_sawyer.log). The Ant's speed is measured on MuJoCo
# Warp by docs/gpu/warp_bench.sh; the MJX-JAX Ant rows here have not run yet.
OUT="${OUT:-runs/gpu}"
mkdir -p "$OUT"
WORK="${WORK:-$(mktemp -d)}"  # CSVs and profiles
[ -f .whl/install.sh ] && source .whl/install.sh  # optional: locally staged wheels
(
nvidia-smi --query-gpu=name,memory.total --format=csv
python -m experiments.bench_envs --envs AntUMaze,SawyerPegPush,SawyerPegPickPlace --batch 4096,32768 --steps 50 --csv $WORK/e0.csv
B="--envs AntUMaze --batch 32768 --steps 50 --set timestep=0.0071428571 --set frame_skip=7"
python -m experiments.bench_envs $B --csv $WORK/e1.csv
python -m experiments.bench_envs $B --set solver_iterations=3 --set ls_iterations=6 --csv $WORK/e2.csv
python -m experiments.bench_envs --envs AntUMaze --batch 32768 --steps 50 --profile $WORK/prof_ant --csv $WORK/e3.csv
) 2>&1 | grep -v warp | tee "$OUT/envs_next.log"
