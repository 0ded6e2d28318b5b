#!/bin/bash
# The paper's headline on one GPU, in about END seconds (default 570), from the repository root:
#   bash docs/gpu/headline_sweeps.sh
# First (TRAINER=1, the default) where a training round's time goes for 1 and 16 seeds, then
# the mazes in ENVS (default all three), SEEDS seeds each (default 5), one vmapped program per
# maze, the programs side by side on the card (an equal share of 90% of its memory each),
# time-boxed to what is left of END seconds. EXTRA is passed on to every sweep.
# Output under $OUT (default runs/gpu): card.txt, bench_trainer.log, <env>.log per maze and
# sw.tgz, every sweep's metrics re-packed every 20 s (the sweeps themselves write under $WORK,
# default a fresh temporary directory).
# A buffer of 1M transitions holds a whole 1M-step run, so it changes nothing against the
# preset's 3M but saves memory and checkpoint time.
# The open Spiral question (its critics diverged at the reference's SAC Adam ε 1e-8, with
# positive reward maxima; docs/RESULTS.md), as 12 members of one program:
#   ENVS=PointSpiralMaze TRAINER=0 SEEDS=3 EXTRA="--grid eps=1e-8,1e-2 reward_max=inf,0" \
#     bash docs/gpu/headline_sweeps.sh
OUT="${OUT:-runs/gpu}"
mkdir -p "$OUT"
[ -f .whl/install.sh ] && source .whl/install.sh  # optional: locally staged wheels
WORK="${WORK:-$(mktemp -d)}"
END=${END:-570}
ENVS=${ENVS:-"PointUMaze PointNMaze PointSpiralMaze"}
FRAC=$(python3 -c "print(round(0.9 / len('$ENVS'.split()), 2))")
PRESET="--preset official --utd 0.5"
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$OUT/card.txt"
if [ "${TRAINER:-1}" = 1 ]; then
  timeout 200 python -m experiments.bench_trainer --seeds 1,16 $PRESET --set cnml_outer_points=255 \
    --repeats 2 --csv "$WORK/bench_trainer.csv" 2>&1 | grep -v "warp" | tee "$OUT/bench_trainer.log"
fi
LIMIT=$((END - SECONDS - 80))
echo "sweep time limit ${LIMIT} s"
COMMON="--seeds ${SEEDS:-5} $PRESET --total-env-steps 1000000 --buffer-capacity 1000000 --cnml-outer-points 255 \
  --checkpoint-every 100000000 --time-limit-s $LIMIT ${EXTRA:-}"
sync_out() {
  (cd "$WORK/sw" 2>/dev/null && find . \( -name metrics.jsonl -o -name metrics.csv -o -name 'summary.*' \
    -o -name curves.png -o -name config.json -o -name hparams.json \) | tar -czf "$OUT/sw.tgz" -T -)
}
mkdir -p "$WORK/sw"
for env in $ENVS; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=$FRAC timeout $((LIMIT + 70)) python -m experiments.sweep --env $env \
    $COMMON --out "$WORK/sw/$env" > "$OUT/$env.log" 2>&1 &
done
while [ -n "$(jobs -r)" ]; do sleep 20; sync_out; done
wait
sync_out
for env in $ENVS; do
  echo "== $env"; tr '\r' '\n' < "$OUT/$env.log" | grep -v "warp" | tail -n 12
done
