#!/bin/bash
# One GPU call (about 3 min) for issue #4's next step: solver settings that already pass the CPU
# behaviour tests (session 4: Ant 3 / 6 passes tests/test_ant_maze.py but flips more often in
# native MuJoCo (ant_maze.py docstring), 2 / 4 and 4 / 4 fail the gait test; Sawyer 2 / 2
# passes tests/test_sawyer_peg.py) next to the defaults at 32,768 envs,
# the CG solver for PointUMaze (passes its CPU tests; fails Sawyer's contact-outcome test),
# and the point-maze table at the new 2 / 4 default. Adopt a setting only where it is faster and
# its tests pass.
source .whl/install.sh
B="--batch 32768 --steps 50"
(
nvidia-smi --query-gpu=name,memory.total --format=csv
python -m experiments.bench_envs --envs AntUMaze,SawyerPegPush $B --csv /tmp/e0.csv
python -m experiments.bench_envs --envs AntUMaze $B --set solver_iterations=3 --set ls_iterations=6 --csv /tmp/e1.csv
python -m experiments.bench_envs --envs SawyerPegPush $B --set solver_iterations=2 --set ls_iterations=2 --csv /tmp/e2.csv
python -m experiments.bench_envs --envs PointUMaze --batch 131072 --steps 500 --set solver=\"CG\" --csv /tmp/e4.csv
python -m experiments.bench_envs --envs PointUMaze,PointNMaze,PointSpiralMaze --batch 4096,32768,131072 --steps 500 --csv /tmp/e3.csv
) 2>&1 | grep -v warp | tee "$OUT/envs_next.log"
