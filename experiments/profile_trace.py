"""Device-side profile of one jitted call: where the accelerator's time goes.

    python -m experiments.profile_trace build/profile/PointUMaze_131072   # summarise a trace dir

Benchmarks take ``--profile DIR``: after timing, they run their program once more under
`jax.profiler.trace` (with a Perfetto JSON export) and print `summarize`'s table. The table
answers the question a speed bar needs answered: is the card busy (compute- or memory-bound
kernels) or idle between small kernels (launch / while-loop synchronisation bound)?

- span: first kernel start to last kernel end on the device;
- busy: the union of kernel intervals (overlapping streams counted once); busy/span = occupancy;
- kernels: how many ran and their mean duration (a few µs each = launch-bound);
- the top kernels by total time, names as XLA gives them (fusion kinds, cuBLAS gemms, …).

On a CPU-only machine the "device" rows are XLA's host compute threads, which is enough for a
smoke run but not a GPU figure.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import sys
from collections.abc import Callable

import jax


def capture(fn: Callable[[], object], log_dir: str) -> str:
    """Run fn() once (it should already be compiled and warm) under the profiler; → the path
    of the Perfetto JSON trace written under log_dir."""
    os.makedirs(log_dir, exist_ok=True)
    before = set(_traces(log_dir))
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        jax.block_until_ready(fn())
    new = sorted(set(_traces(log_dir)) - before, key=os.path.getmtime)
    if not new:
        raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {log_dir!r}")
    return new[-1]


def _traces(log_dir: str) -> list[str]:
    return glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)


def _device_events(events: list[dict]) -> list[dict]:
    """Kernel events: GPU stream threads if there are any, else XLA's CPU compute threads."""
    proc = {e["pid"]: e["args"]["name"] for e in events
            if e.get("ph") == "M" and e.get("name") == "process_name"}
    thread = {(e["pid"], e.get("tid")): e["args"]["name"] for e in events
              if e.get("ph") == "M" and e.get("name") == "thread_name"}
    device = {p for p, n in proc.items() if "GPU" in n or n.startswith("/device:")}
    xs = [(e, thread.get((e["pid"], e.get("tid")), "")) for e in events
          if e.get("ph") == "X" and "dur" in e]
    # Streams carry the kernels; the "XLA Ops"/"XLA Modules" lines repeat them.
    for keep in (lambda e, t: e["pid"] in device and t.startswith("Stream"),
                 lambda e, t: e["pid"] in device and not t.startswith("XLA"),
                 lambda e, t: "Eigen" in t):
        kernels = [e for e, t in xs if keep(e, t)]
        if kernels:
            return kernels
    return []


def _union_us(intervals: list[tuple[float, float]]) -> float:
    total, end = 0.0, -float("inf")
    for s, e in sorted(intervals):
        if e > end:
            total += e - max(s, end)
            end = e
    return total


def _group(name: str) -> str:
    """'loop_fusion.12' / 'input_reduce_fusion_3' → 'loop_fusion' / 'input_reduce_fusion'."""
    return re.sub(r"([._]\d+)+$", "", name)


def summarize(path: str, top: int = 12, out=sys.stdout) -> dict:
    """Print the occupancy and the top kernels of a trace (file or directory); → the figures."""
    if os.path.isdir(path):
        found = sorted(_traces(path), key=os.path.getmtime)
        if not found:
            raise FileNotFoundError(f"no perfetto_trace.json.gz under {path!r}")
        path = found[-1]
    with gzip.open(path, "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    ks = _device_events(events)
    if not ks:
        names = sorted({e["args"]["name"] for e in events if e.get("name") == "thread_name"})
        raise ValueError(f"{path!r} holds no device kernel events; threads: {names}")
    start = min(e["ts"] for e in ks)
    end = max(e["ts"] + e["dur"] for e in ks)
    span = end - start
    busy = _union_us([(e["ts"], e["ts"] + e["dur"]) for e in ks])
    by = collections.defaultdict(lambda: [0.0, 0])
    for e in ks:
        g = by[_group(e["name"])]
        g[0] += e["dur"]
        g[1] += 1
    total = sum(e["dur"] for e in ks)
    res = {"span_ms": span / 1e3, "busy_ms": busy / 1e3, "occupancy": busy / max(span, 1e-9),
           "kernels": len(ks), "mean_kernel_us": total / len(ks),
           "top": sorted(((n, t / 1e3, c) for n, (t, c) in by.items()), key=lambda r: -r[1])[:top]}
    print(f"profile {path}\n  span {res['span_ms']:.2f} ms  busy {res['busy_ms']:.2f} ms "
          f"({100 * res['occupancy']:.0f}%)  kernels {res['kernels']}  mean "
          f"{res['mean_kernel_us']:.1f} µs", file=out)
    for name, ms, count in res["top"]:
        print(f"  {100 * ms * 1e3 / total:5.1f}%  {ms:9.3f} ms  ×{count:<6d} {name[:90]}", file=out)
    out.flush()
    return res


def profile(fn: Callable[[], object], log_dir: str, top: int = 12) -> dict:
    """capture + summarize."""
    return summarize(capture(fn, log_dir), top=top)


def profile_step(step: Callable, state, log_dir: str, top: int = 12):
    """`profile` of one call of step: state -> (state, out) whose state argument is donated;
    → the new state (the old one is consumed), so the caller can carry on with it."""
    box = [state]

    def once():
        box[0], out = step(box[0])
        return out

    profile(once, log_dir, top)
    return box[0]


if __name__ == "__main__":
    for p in sys.argv[1:] or ["build/profile"]:
        summarize(p)
