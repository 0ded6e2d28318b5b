# Source on the GPU machine from the repo root: MuJoCo Warp (warp-lang 1.18.0, the version
# mujoco-mjx 3.17.0 pins) in two calls. Its wheel is 149 MB, over the device tool's 64 MiB
# carry, so it travels as a zstd tarball (warp-clang.so, examples and tests left out: the CPU
# JIT is not needed on the GPU) split in two parts, one per call; both calls land on the same
# warm machine, which keeps /tmp between calls. Made here with
#   tar cf - warp warp_lang-1.18.0.dist-info | zstd -19 --long=27 -o w.tar.zst; split -n 2 w.tar.zst part.
# (76 MB) and carried as .wpa/part.aa in the first call and .wpb/part.ab in the second, beside
# .wx in the first: the wheels the env benchmarks need (brax, mujoco, mujoco-mjx, tyro …; the
# image has jax and the rest). The GPU image has no zstd: .wpb also carries this machine's
# /usr/bin/zstd with its liblzma.so.5 and liblz4.so.1 (both x86-64). The first call can run
# anything else; the second must follow within the machine's 30 s idle time (session 6: after
# a 40 s gap the machine was taken back, and the first part with it).
mkdir -p /tmp/site /tmp/wparts
for d in .wpa .wpb; do
  [ -x "$d/zstd" ] && export PATH=$PWD/$d:$PATH LD_LIBRARY_PATH=$PWD/$d:${LD_LIBRARY_PATH:-}
done
cp .wp*/part.* /tmp/wparts/ 2>/dev/null
if [ -d .wx ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site .wx/*.whl || return 1
fi
if [ ! -d /tmp/site/warp ] && [ -f /tmp/wparts/part.aa ] && [ -f /tmp/wparts/part.ab ]; then
  cat /tmp/wparts/part.aa /tmp/wparts/part.ab | zstd -d --long=27 -q | tar xf - -C /tmp/site || return 1
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_triton_gemm_any=true"
ls /tmp/wparts; [ -d /tmp/site/warp ] && echo "warp staged" || echo "warp not staged yet"
