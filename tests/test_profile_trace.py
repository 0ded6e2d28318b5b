"""The profile summary on a hand-built Perfetto trace: GPU stream kernels only (the XLA Ops line
repeats them), busy time as the union of overlapping kernels, names grouped by fusion kind."""

import gzip
import json

import pytest

from experiments import profile_trace


def _write(tmp_path, events):
    path = tmp_path / "perfetto_trace.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)
    return str(path)


def _meta(pid, tid, proc, thread):
    return [{"ph": "M", "pid": pid, "name": "process_name", "args": {"name": proc}},
            {"ph": "M", "pid": pid, "tid": tid, "name": "thread_name", "args": {"name": thread}}]


def _x(pid, tid, ts, dur, name):
    return {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": name}


def test_summary_counts_stream_kernels_once(tmp_path):
    ev = (_meta(1, 10, "/device:GPU:0", "Stream #7(Compute)")
          + _meta(1, 11, "/device:GPU:0", "XLA Ops")
          + _meta(2, 20, "/host:CPU", "python"))
    ev += [_x(1, 10, 0, 10, "loop_fusion.12"), _x(1, 10, 5, 10, "loop_fusion_3"),  # overlap
           _x(1, 10, 40, 20, "gemm_fusion"),
           _x(1, 11, 0, 60, "fusion.1"),  # the XLA Ops line: not a kernel
           _x(2, 20, 0, 1000, "PjitFunction(run)")]
    res = profile_trace.summarize(_write(tmp_path, ev))
    assert res["kernels"] == 3
    assert res["span_ms"] == pytest.approx(0.060)
    assert res["busy_ms"] == pytest.approx(0.035)  # [0, 15] ∪ [40, 60]
    assert res["occupancy"] == pytest.approx(35 / 60)
    top = {name: (ms, n) for name, ms, n in res["top"]}
    assert top["loop_fusion"] == (pytest.approx(0.020), 2)
    assert top["gemm_fusion"] == (pytest.approx(0.020), 1)
    assert "fusion" not in top and "PjitFunction(run)" not in top


def test_summary_without_kernels_names_the_threads(tmp_path):
    path = _write(tmp_path, _meta(2, 20, "/host:CPU", "python") + [_x(2, 20, 0, 5, "f")])
    with pytest.raises(ValueError, match="python"):
        profile_trace.summarize(path)
    (tmp_path / "sub").mkdir()
    with pytest.raises(FileNotFoundError, match="no perfetto_trace"):
        profile_trace.summarize(str(tmp_path / "sub"))
