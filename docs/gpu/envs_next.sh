#!/bin/bash
# One GPU call (about 3 min) for issue #4's next step. Session 5 ran the previous version of this
# script (docs/gpu/session5.log): Sawyer 2 / 2 solver iterations 4.02M env steps/s at 32,768
# (now the default), Ant 3 / 6 0.76M, PointUMaze with CG 56.2M. Left to measure: the README
# table at 4,096 and 32,768 envs for Ant and both Sawyer tasks at their current defaults, and
# the Ant settings that pass tests/test_ant_maze.py on the CPU (session 5): 7 Euler substeps
# (native flip rates 3.9% / 1.6% vs 3.1% / 0.8% at 8), alone and with 3 / 6 iterations. Failed
# there, so not measured: 4 contact slots (gait median 0.96 < 1.0), the CG solver (6 of 16 ants
# flip), 2 / 4 and 4 / 4 iterations (session 4). Adopt a setting only where it is faster.
# Session 6 (H100) measured the Sawyer rows (3.85M / 3.85M at 32,768) and moved the Ant's
# speed question to MuJoCo Warp (docs/gpu/warp_bench.sh); the MJX-JAX Ant rows here are unrun.
[ -f .whl/install.sh ] && source .whl/install.sh  # else the caller set PYTHONPATH
(
nvidia-smi --query-gpu=name,memory.total --format=csv
python -m experiments.bench_envs --envs AntUMaze,SawyerPegPush,SawyerPegPickPlace --batch 4096,32768 --steps 50 --csv /tmp/e0.csv
B="--envs AntUMaze --batch 32768 --steps 50 --set timestep=0.0071428571 --set frame_skip=7"
python -m experiments.bench_envs $B --csv /tmp/e1.csv
python -m experiments.bench_envs $B --set solver_iterations=3 --set ls_iterations=6 --csv /tmp/e2.csv
python -m experiments.bench_envs --envs AntUMaze --batch 32768 --steps 50 --profile /tmp/prof_ant --csv /tmp/e3.csv
) 2>&1 | grep -v warp | tee "$OUT/envs_next.log"
