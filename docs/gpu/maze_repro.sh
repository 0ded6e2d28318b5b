#!/bin/bash
# The point-maze reproduction on one GPU, from the repository root:
#   bash docs/gpu/maze_repro.sh
# RUNS lists ENV:PRESET:ENV_STEPS[:CURRICULUM[:FLAGS]] (CURRICULUM default: outpace, see
# outpace_jax/curricula; any env works, e.g. AntUMaze:official:1000000 or
# PointUMaze:official:100000:hgg; FLAGS: that program's own sweep flags joined by +, e.g.
# PointUMaze:paper:50000::--grid+reward_margin=0.3,1.0, which also name its directory); each
# is one sweep program of SEEDS seeds (default 5) at the reference's update ratio (one SAC
# update per env step, one episode per round), evaluated every 2,000 env steps on 10 episodes
# at the final goal. The programs run side by side, time-boxed to what is left of END seconds
# (default 560): on a machine of several GPUs, program i on GPU i mod (number of GPUs), and the
# programs that share a card an equal share of 90% of its memory each; each sweep's own time
# limit leaves RESERVE seconds (default 70) of END for its start, its last round, its
# checkpoint and the packing of the outputs. A program that runs
# out of time leaves a checkpoint in $WORK/<name> (default WORK=runs/maze_repro; <name> as
# name() below) and the next invocation with the same WORK resumes it; finished ones are
# skipped (DONE marker); compiled programs are cached in $WORK/jax_cache. EXTRA is passed on
# to every sweep.
# Output under $OUT (default runs/gpu): card.txt, and logs.tgz with one log per program (the
# logs themselves in WORK, appended to by every invocation) and sw.tgz with every member's
# metrics, config and the summaries, both re-packed every 20 s; at the end jax_cache.tgz, the
# compiled programs (over 15 MiB in parts jax_cache.tgz.00, .01, … of 15 MiB, at most 4, so
# that each comes back from a machine that returns files of up to 16 MiB; CACHE_OUT=0 leaves
# it out). Seven files at most, whatever the number of programs.
# DETACH=SECONDS starts the programs as detached processes (setsid) that outlive this
# script, each with that time limit for its whole run (compilation included); the script then
# watches them until END and returns, leaving them running. A later invocation with the same
# WORK finds them running (their PID file in WORK) and watches again, so one program of 1M
# Ant steps runs as one process (one compilation, no checkpoint reloads) across several
# invocations of END seconds each.
# CACHE_IN=path/to/jax_cache.tgz (or its parts' common name) unpacks such an archive into the
# cache first, so that a fresh machine with the same card type skips the
# compiles of the same programs (same code, RUNS and EXTRA; a sweep with --compile-threads,
# which compiles each piece ahead of its first call, and one that compiles as it goes share
# every cached program but the policy's collect).
# A main buffer of 1M transitions holds a whole run of up to 1M steps, so it changes nothing
# against the preset's 3M but saves memory and checkpoint time. The meta-NML outer set is 255
# points per class (the reference: 1,023), which makes each epoch about 2.4x cheaper; on the
# Ant it changes the curricula (docs/RESULTS.md), so add +--cnml-outer-points+1023 to FLAGS
# for the reference's.
OUT="${OUT:-runs/gpu}"
WORK="${WORK:-runs/maze_repro}"
mkdir -p "$OUT" "$WORK"
# Compiled programs persist beside the checkpoints, so a resumed program skips its compile.
export JAX_COMPILATION_CACHE_DIR="${JAX_COMPILATION_CACHE_DIR:-$(cd "$WORK" && pwd)/jax_cache}"
# jax keys every cached program also by the path of XLA's autotuning cache, which it puts
# inside the compilation cache: off, the keys do not depend on where the cache lies, and an
# archive of it can be unpacked anywhere (a program found in the cache is not autotuned again).
export JAX_PERSISTENT_CACHE_ENABLE_XLA_CACHES="${JAX_PERSISTENT_CACHE_ENABLE_XLA_CACHES:-none}"
if [ -n "${CACHE_IN:-}" ]; then
  parts=("$CACHE_IN"); [ -f "$CACHE_IN" ] || parts=("$CACHE_IN".[0-9][0-9])
  mkdir -p "$JAX_COMPILATION_CACHE_DIR" && cat "${parts[@]}" | tar -xz -C "$JAX_COMPILATION_CACHE_DIR" \
    || { echo "CACHE_IN=$CACHE_IN: cannot unpack it into $JAX_COMPILATION_CACHE_DIR" >&2; exit 1; }
fi
[ -f .whl/install.sh ] && source .whl/install.sh  # optional: locally staged wheels
# Programs compiled up front (EXTRA="--compile-threads N") and lazily share their cache keys
# but for the policy's collect: a later call with another EXTRA compiles that one again.
if [ -f "$WORK/EXTRA" ] && [ "$(cat "$WORK/EXTRA")" != "${EXTRA:-}" ]; then
  echo "note: EXTRA='${EXTRA:-}' differs from the first call's '$(cat "$WORK/EXTRA")' in $WORK;" \
       "the policy's collect program compiles again"
fi
[ -f "$WORK/EXTRA" ] || echo "${EXTRA:-}" > "$WORK/EXTRA"
END=${END:-560}
RUNS=${RUNS:-"PointUMaze:official:100000 PointNMaze:official:250000 PointSpiralMaze:official:600000"}
todo=()
# The run's directory (and log) name: env-preset, plus the curriculum when it is not outpace,
# plus the program's own flags (e.g. -grid_reward_margin=0.3_1.0).
name() {
  local n="$1-$2"
  [ -n "$3" ] && [ "$3" != outpace ] && n="$n-$3"
  [ -n "$4" ] && n="$n-$(echo "$4" | sed 's/--//g; s/[+,]/_/g')"
  echo "$n"
}
for run in $RUNS; do
  IFS=: read -r env preset steps cur flags <<< "$run"
  [ -f "$WORK/$(name "$env" "$preset" "$cur" "$flags")/DONE" ] || todo+=("$run")
done
[ ${#todo[@]} -gt 0 ] || { echo "nothing left to run in $WORK"; exit 0; }
# One GPU per program where there are several; the programs on one card share its memory.
NGPU=$(nvidia-smi -L 2>/dev/null | grep -c "^GPU")
CARDS=$(( NGPU > 0 ? NGPU : 1 ))  # no nvidia-smi (a CPU dry run): one device
PER_CARD=$(( (${#todo[@]} + CARDS - 1) / CARDS ))
FRAC=$(python3 -c "print(round(0.9 / $PER_CARD, 2))")
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$OUT/card.txt"
LIMIT=${DETACH:-$((END - SECONDS - ${RESERVE:-70}))}
echo "${#todo[@]} programs on $CARDS card(s), sweep time limit ${LIMIT} s"
# A detached program's PID file names a process still running: that program is watched, not started.
running() { [ -f "$1/PID" ] && kill -0 "$(cat "$1/PID")" 2>/dev/null; }
sync_out() {
  (cd "$WORK" && find . \( -name metrics.jsonl -o -name metrics.csv -o -name 'summary.*' \
    -o -name curves.png -o -name config.json -o -name hparams.json \) | tar -czf "$OUT/sw.tgz" -T -)
  (cd "$WORK" && find . -maxdepth 1 -name '*.log' | tar -czf "$OUT/logs.tgz" -T -)
}
i=0
dirs=()
for run in "${todo[@]}"; do
  IFS=: read -r env preset steps cur flags <<< "$run"
  n=$(name "$env" "$preset" "$cur" "$flags")
  dir="$WORK/$n"
  gpu=""
  [ "$CARDS" -gt 1 ] && gpu="CUDA_VISIBLE_DEVICES=$((i % CARDS))"
  i=$((i + 1))
  if compgen -G "$dir/checkpoints/*" > /dev/null; then
    where="--resume $dir"
  else
    where="--out $dir"
  fi
  dirs+=("$dir")
  if running "$dir"; then echo "$n: running since an earlier call, watched"; continue; fi
  log="$WORK/$n.log"
  cmd="env $gpu XLA_PYTHON_CLIENT_MEM_FRACTION=$FRAC timeout $((LIMIT + 90)) python -m experiments.sweep \
     --env $env --preset $preset --seeds ${SEEDS:-5} --total-env-steps $steps \
     --eval-every 2000 --buffer-capacity 1000000 --cnml-outer-points 255 \
     --curriculum ${cur:-outpace} --checkpoint-every 100000000 --time-limit-s $LIMIT \
     $where ${EXTRA:-} ${flags//+/ } >> $log 2>&1
   grep -q 'time limit' <(tail -c 4000 $log) || touch $dir/DONE"
  if [ -n "${DETACH:-}" ]; then
    mkdir -p "$dir"
    setsid bash -c "$cmd" > /dev/null 2>&1 < /dev/null &
    echo $! > "$dir/PID"
  else
    bash -c "$cmd" &
  fi
done
if [ -n "${DETACH:-}" ]; then
  # Watch until every program has ended or END is near (what is left for the packing below).
  while [ $SECONDS -lt $((END - 30)) ]; do
    alive=0
    for dir in "${dirs[@]}"; do running "$dir" && alive=1; done
    [ $alive = 1 ] || break
    sleep 20; sync_out
  done
else
  while [ -n "$(jobs -r)" ]; do sleep 20; sync_out; done
  wait
fi
sync_out
if [ "${CACHE_OUT:-1}" != 0 ] && (cd "$JAX_COMPILATION_CACHE_DIR" && tar -czf "$OUT/jax_cache.tgz" .); then
  size=$(stat -c %s "$OUT/jax_cache.tgz")
  if [ "$size" -gt 62914560 ]; then
    echo "jax_cache.tgz: $size bytes, more than 4 parts of 15 MiB; not kept"; rm -f "$OUT/jax_cache.tgz"
  elif [ "$size" -gt 15728640 ]; then
    split -d -b 15M "$OUT/jax_cache.tgz" "$OUT/jax_cache.tgz." && rm -f "$OUT/jax_cache.tgz"
  fi
fi
for run in "${todo[@]}"; do
  IFS=: read -r env preset steps cur flags <<< "$run"
  n=$(name "$env" "$preset" "$cur" "$flags")
  echo "== $n"; running "$WORK/$n" && echo "(still running)"
  tr '\r' '\n' < "$WORK/$n.log" | grep -v "warp" | tail -n 9
done
