"""Sweeps over several processes (issue #23): the sweep program started as 2 local processes
(CPU collectives through gloo, 2 host devices each, coordinator on 127.0.0.1) against the same
sweep in one process, an independent reference: with `--members map` and no fused
multiply-adds every member's metrics equal bit for bit (each device loops over its own members,
whatever the process layout), with "vmap" to float32 rounding. The 2-process checkpoint is
resumed in one process (the files are those of a one-process sweep), and a process that dies
makes the other stop with an error naming it, within a bounded time.

XLA flags and jax.distributed are set once per process, so every sweep runs as a child process
of the real command line (`python -m experiments.sweep`), each with a timeout."""

import dataclasses
import json
import os
import re
import socket
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from outpace_jax import sweep as sw
from outpace_jax.config import TrainConfig
from tests.test_trainer import TINY

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NO_FMA = "--xla_cpu_max_isa=AVX"  # bit for bit needs no fused multiply-adds (over_members)
PER_ROUND = TINY.num_envs * 100  # env steps of one round (PointUMaze's horizon is 100)
# 4 members; the two with lr = nan go NaN in round 1's SAC update and must be marked failed
# while the others go on (on process 1: members 2 and 3)
GRID = ["--seeds", "2", "--grid", "lr=1e-4,nan"]
CHILD_TIMEOUT_S = 1200  # one child's compile + a few rounds on a loaded 2-core machine


def tiny_flags(config: TrainConfig = TINY) -> list[str]:
    """The TrainConfig fields where `config` differs from the default, as command-line flags."""
    default, flags = TrainConfig(), []
    for f in dataclasses.fields(TrainConfig):
        value = getattr(config, f.name)
        if value != getattr(default, f.name):
            flags.append("--" + f.name.replace("_", "-"))
            flags += [str(v) for v in value] if isinstance(value, tuple) else [str(value)]
    return flags


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(out: str, rounds: int, members: str, log: str, devices: int, xla: str = "",
          process: tuple[int, int, int] | None = None, resume: bool = False,
          extra: tuple[str, ...] = ()) -> subprocess.Popen:
    """One sweep process of `rounds` rounds writing to `log`; process = (process_id,
    num_processes, port), or None for a sweep alone."""
    env = {**os.environ, "PYTHONPATH": ROOT, "MPLBACKEND": "Agg",
           "XLA_FLAGS": f"{xla} --xla_force_host_platform_device_count={devices}".strip()}
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(ROOT, "build", "jax_cache"))
    cmd = [sys.executable, "-m", "experiments.sweep", *tiny_flags(), *GRID,
           "--total-env-steps", str(rounds * PER_ROUND), "--members", members,
           "--checkpoint-every", str(PER_ROUND), "--resume" if resume else "--out", out, *extra]
    if process is not None:
        pid, n, port = process
        cmd += ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                "--process-id", str(pid)]
    with open(log, "w") as f:
        return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)


def run(out: str, rounds: int, members: str, tmp: str, devices: int, xla: str = "",
        n_processes: int = 1, resume: bool = False) -> list[str]:
    """A sweep in n_processes local processes (`devices` each), every wait capped; fails with
    the tail of the log of any process that did not end well; returns the logs' text."""
    port = free_port()
    logs = [os.path.join(tmp, f"{os.path.basename(out)}-{'resume' if resume else 'run'}-{i}.log")
            for i in range(n_processes)]
    procs = [start(out, rounds, members, log, devices, xla,
                   None if n_processes == 1 else (i, n_processes, port), resume)
             for i, log in enumerate(logs)]
    deadline = time.time() + CHILD_TIMEOUT_S
    try:
        for p in procs:
            p.wait(timeout=max(deadline - time.time(), 1))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
    texts = [open(log).read() for log in logs]
    bad = [(i, p.returncode, t[-3000:]) for i, (p, t) in enumerate(zip(procs, texts,
                                                                       strict=True))
           if p.returncode != 0]
    assert not bad, bad
    return texts


def records(out: str) -> dict[str, list[dict]]:
    """Every member's metrics.jsonl rows, without the wall-clock."""
    out_ = {}
    for d in sorted(os.listdir(out)):
        path = os.path.join(out, d, "metrics.jsonl")
        if os.path.isfile(path):
            with open(path) as f:
                out_[d] = [{k: v for k, v in json.loads(line).items() if k != "wall_s"}
                           for line in f]
    return out_


def summary(out: str) -> list[dict]:
    with open(os.path.join(out, "summary.csv")) as f:
        keys, *rows = [line.split(",") for line in f.read().splitlines()]
    return [{k: v for k, v in zip(keys, row, strict=True) if k != "wall_s"} for row in rows]


def assert_same(got: dict, want: dict, exact: bool) -> None:
    assert list(got) == list(want) and len(want) == 4, (list(got), list(want))
    for member in want:
        assert len(got[member]) == len(want[member]), member
        for a, b in zip(got[member], want[member], strict=True):
            assert a.keys() == b.keys(), (member, a.keys() ^ b.keys())
            if exact:  # NaN equals NaN here: the failed members' numbers are compared too
                np.testing.assert_equal(a, b, err_msg=member)
                continue
            for k in b:
                np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-3 if k == "goals"
                                           else 1e-6, err_msg=f"{member} {k}")


# ---- in-process: the helpers on this process's 4 host devices (conftest) --------------------

def test_members_pad_to_a_checkpoint():
    """Resuming on another device count pads to the checkpoint's member count."""
    settings = [{"L": 0.1}]
    assert len(sw.members(3, settings, n_devices=1)) == 3
    mems = sw.members(3, settings, n_devices=1, pad_to=4)  # saved on 2 hosts × 2 devices
    assert len(mems) == 4 and mems[3].padding and mems[3].seed == mems[2].seed
    with pytest.raises(ValueError, match="holds 2 members"):
        sw.members(3, settings, n_devices=1, pad_to=2)
    with pytest.raises(ValueError, match="divides over 4 devices"):
        sw.members(3, settings, n_devices=4, pad_to=6)


@pytest.mark.skipif(jax.device_count() < 4, reason="needs 4 (host) devices")
def test_put_local_gather_one_process():
    """One process holds every member; put_members shards the host rows, gather returns them."""
    sharding = sw.member_sharding(8)
    assert sw.local_members(sharding, 8) == list(range(8))
    host = {"a": np.arange(8.0, dtype=np.float32), "b": np.arange(24, dtype=np.int32)
            .reshape(8, 3)}
    tree = sw.put_members(host, sharding)
    assert [s.index[0] for s in tree["a"].addressable_shards] == [
        slice(0, 2), slice(2, 4), slice(4, 6), slice(6, 8)]
    back = sw.gather(jax.tree.map(lambda x: x * 2, tree), "unused in one process", 1)
    np.testing.assert_array_equal(back["a"], host["a"] * 2)
    np.testing.assert_array_equal(back["b"], host["b"] * 2)
    assert isinstance(back["b"], np.ndarray) and back["b"].dtype == np.int32
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(8)])
    np.testing.assert_array_equal(np.asarray(sw.put_members(keys, sharding)), keys)


# ---- across processes ----------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("members", ["map", "vmap"])
def test_two_processes_equal_one_and_resume_in_one(tmp_path, members):
    """2 processes × 2 devices run rounds 0–1 of a 4-member sweep; one process resumes the
    checkpoint for round 2; every member's metrics equal the same 3 rounds in one process
    (map: bit for bit, on 2 devices, a different layout; vmap: to float32 rounding on 4
    devices, the same layout, as vmap's batched reductions depend on the members per device)."""
    exact = members == "map"
    xla, devices_alone = (NO_FMA, 2) if exact else ("", 4)
    tmp = str(tmp_path)
    ref, two = os.path.join(tmp, "ref"), os.path.join(tmp, "two")
    run(ref, 3, members, tmp, devices_alone, xla)
    logs = run(two, 2, members, tmp, 2, xla, 2)
    assert "| member |" in logs[0] and "| member |" not in logs[1]  # process 0's summary
    assert "4 device(s) of 2 process(es)" in logs[0]
    assert os.path.isfile(os.path.join(two, "curves.png"))
    with open(os.path.join(two, "checkpoints", str(2 * PER_ROUND) + ".json")) as f:
        meta = json.load(f)
    assert meta["round"] == 2 and meta["members"] == 4
    assert meta["failed"] == [False, False, True, True]  # the lr = nan members, both processes'
    with open(os.path.join(two, "summary.csv")) as f:
        assert [line.rsplit(",", 1)[1] for line in f.read().splitlines()[1:]] == [
            "False", "False", "True", "True"]
    first = records(two)  # two rounds, then that call's final evaluation
    assert all([r.get("final", False) for r in rows] == [False, False, True]
               for rows in first.values())
    run(two, 3, members, tmp, devices_alone, xla, resume=True)
    assert_same(records(two), records(ref), exact)
    if exact:  # final evaluation, failed flags: the summary without the wall-clock
        assert summary(two) == summary(ref)


# What jax's coordination service prints when the process that dies is process 1 (it names
# the process whose heartbeats stopped) or process 0 (the coordinator: its service is gone).
DEATH = {1: r"[Tt]ask 1 heartbeat timeout|stopped sending heartbeats\):\s*1",
         0: r"remote target coordination_service|coordination service"}


@pytest.mark.slow
@pytest.mark.parametrize("dead", [1, 0])
def test_dead_process_stops_the_other(tmp_path, dead):
    """Process `dead` is killed after its first round; the other must exit with an error that
    names it within the heartbeat timeout plus a margin, not hang."""
    tmp, out = str(tmp_path), os.path.join(str(tmp_path), "dead")
    port = free_port()
    logs = [os.path.join(tmp, f"p{i}.log") for i in range(2)]
    heartbeat = 5
    flags = ("--heartbeat-timeout-s", str(heartbeat), "--shutdown-timeout-s", "20")
    procs = [start(out, 30, "map", log, 2, NO_FMA, (i, 2, port), extra=flags)
             for i, log in enumerate(logs)]
    survivor = procs[1 - dead]
    try:
        # process 0 holds members 0 and 1, process 1 members 2 and 3: wait (capped) for the
        # first metrics row of the process to kill
        prefix, watched = f"{2 * dead:03d}_", None
        deadline = time.time() + CHILD_TIMEOUT_S
        while time.time() < deadline and all(p.poll() is None for p in procs):
            if watched is None and os.path.isdir(out):
                mine = [d for d in sorted(os.listdir(out)) if d.startswith(prefix)]
                watched = os.path.join(out, mine[0], "metrics.jsonl") if mine else None
            if watched and os.path.isfile(watched) and os.path.getsize(watched) > 0:
                break
            time.sleep(1)
        assert all(p.poll() is None for p in procs), [open(log).read()[-2000:] for log in logs]
        assert watched and os.path.getsize(watched) > 0, f"process {dead} wrote no round in time"
        procs[dead].kill()
        killed = time.time()
        rc = survivor.wait(timeout=heartbeat + 90)
        elapsed = time.time() - killed
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
    text = open(logs[1 - dead]).read()
    assert rc != 0, text[-3000:]
    assert elapsed < heartbeat + 60, (elapsed, text[-3000:])
    assert re.search(DEATH[dead], text), text[-3000:]
    print(f"process {1 - dead} stopped {elapsed:.1f} s after process {dead} was killed")
