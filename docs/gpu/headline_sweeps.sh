#!/bin/bash
# One GPU call (about 570 s): the paper's headline on one card — PointUMaze, PointNMaze and
# PointSpiralMaze, 5 seeds each, one vmapped program per maze, the three programs side by side
# (30% of the card's memory each), time-boxed; metrics are copied to $OUT as they are written.
source .whl/install.sh
LIMIT=${LIMIT:-480}
COMMON="--seeds 5 --preset official --utd 0.5 --total-env-steps 1000000 --cnml-outer-points 255 \
  --checkpoint-every 100000000 --time-limit-s $LIMIT"
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$OUT/card.txt"
sync_out() {
  (cd /tmp/sw 2>/dev/null && find . \( -name metrics.jsonl -o -name metrics.csv -o -name 'summary.*' \
    -o -name curves.png -o -name config.json \) | tar -cf - -T - | tar -C "$OUT/sw" -xf -)
}
mkdir -p /tmp/sw "$OUT/sw"
for env in PointUMaze PointNMaze PointSpiralMaze; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 timeout $((LIMIT + 75)) python -m experiments.sweep --env $env \
    $COMMON --out /tmp/sw/$env > "$OUT/$env.log" 2>&1 &
done
while [ -n "$(jobs -r)" ]; do sleep 20; sync_out; done
wait
sync_out
for env in PointUMaze PointNMaze PointSpiralMaze; do
  echo "== $env"; tr '\r' '\n' < "$OUT/$env.log" | grep -v "warp" | tail -n 12
done
