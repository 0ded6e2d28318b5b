# Optional, for a GPU machine without a package index (not needed where pip can install the
# `warp` extra). Source from the repository root: installs warp-lang 1.18.0 (the version
# mujoco-mjx 3.17.0 pins) and other wheels from local copies into /tmp/site and puts it on
# PYTHONPATH. Expected beside the repository root:
#   .wx/*.whl             wheels to install (e.g. brax, mujoco, mujoco-mjx, tyro)
#   .wpa/part.aa, .wpb/part.ab
#                         the two halves of a zstd tarball of the warp-lang wheel's contents
#                         (76 MB without warp-clang.so, examples and tests), made with
#     tar cf - warp warp_lang-1.18.0.dist-info | zstd -19 --long=27 -o w.tar.zst; split -n 2 w.tar.zst part.
#   .wpa/zstd or .wpb/zstd (optional) a zstd binary with its libraries, where the machine has none;
#   or the halves of an xz tarball (`xz -9`, 79 MB), which Python's lzma unpacks with no binary.
# The halves (≈ 40 MB each) may arrive in two steps: sourcing this script after each collects
# them in /tmp/wparts, and the tarball is unpacked once both are there.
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
  if head -c 6 /tmp/wparts/part.aa | grep -q "7zXZ"; then  # an xz tarball: Python unpacks it
    cat /tmp/wparts/part.aa /tmp/wparts/part.ab | python3 -c "import sys, tarfile
tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz').extractall('/tmp/site', filter='data')" || return 1
  else
    cat /tmp/wparts/part.aa /tmp/wparts/part.ab | zstd -d --long=27 -q | tar xf - -C /tmp/site || return 1
  fi
fi
export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_triton_gemm_any=true"
ls /tmp/wparts; [ -d /tmp/site/warp ] && echo "warp staged" || echo "warp not staged yet"
