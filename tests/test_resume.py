"""Resuming a run continues its own saved config: flags may change only the safe fields."""

import dataclasses
import gc
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

from experiments import train as train_cli
from outpace_jax import checkpoint
from outpace_jax.config import TrainConfig, resolve

OFFICIAL = resolve(TrainConfig(env="PointNMaze", preset="official", seed=3, num_envs=4,
                               sac_hidden=(32, 32), total_env_steps=50_000))


@pytest.fixture
def run_dir(tmp_path):
    d = str(tmp_path / "run")
    os.makedirs(d)
    checkpoint.save_config(d, OFFICIAL)
    return d


def test_resume_without_flags_keeps_the_saved_official_config(run_dir):
    args, config = train_cli.parse(["--resume", run_dir])
    assert config == OFFICIAL
    # the fields the preset resolved differ from the code's defaults, so they were not rebuilt
    assert config.preset == "official" and config.temperature_rule == "clipped"
    assert config.f_activation == "tanh" and config.sac_hidden == (32, 32)
    assert config != resolve(TrainConfig(env="PointNMaze"))
    assert args.resume == run_dir


@pytest.mark.parametrize("flags, field, old, new", [
    (["--preset", "paper"], "preset", "'official'", "'paper'"),
    (["--sac-hidden", "64", "64"], "sac_hidden", "(32, 32)", "(64, 64)"),
    (["--seed", "4"], "seed", "3", "4"),
])
def test_resume_refuses_a_conflicting_flag(run_dir, flags, field, old, new):
    with pytest.raises(ValueError, match=rf"{field}: {_re(old)} in .*, {_re(new)} now"):
        train_cli.parse(["--resume", run_dir, *flags])


def test_resume_refuses_the_demo_of_a_full_run(run_dir):
    with pytest.raises(ValueError, match="batch_size: 512 in .*, 256 now"):
        train_cli.parse(["--resume", run_dir, "--demo"])


def test_resume_accepts_safe_overrides(run_dir):
    args, config = train_cli.parse(["--resume", run_dir, "--total-env-steps", "80000",
                                    "--checkpoint-every", "5000", "--time-limit-s", "30"])
    assert config.total_env_steps == 80_000 and config.checkpoint_every == 5000
    assert args.time_limit_s == 30
    assert dataclasses.replace(config, total_env_steps=OFFICIAL.total_env_steps,
                               checkpoint_every=OFFICIAL.checkpoint_every) == OFFICIAL
    # a flag given with the saved value is no change at all
    _, same = train_cli.parse(["--resume", run_dir, "--preset", "official"])
    assert same == OFFICIAL


def test_train_resume_checks_before_building(run_dir):
    """The library entry point refuses too (before any compile)."""
    with pytest.raises(ValueError, match="preset: 'official'"):
        train_cli.train(resolve(TrainConfig(env="PointNMaze")), run_dir=run_dir, resume=True)
    with pytest.raises(ValueError, match="needs the run_dir"):
        train_cli.train(None, resume=True)


def test_config_json_round_trip_and_old_fields(run_dir):
    assert checkpoint.load_config(run_dir) == OFFICIAL
    path = os.path.join(run_dir, "config.json")
    with open(path) as f:
        d = json.load(f)
    with open(path, "w") as f:  # a run written before log_every_rounds was removed
        json.dump({**d, "log_every_rounds": 1}, f)
    assert checkpoint.load_config(run_dir) == OFFICIAL
    with open(path, "w") as f:
        json.dump({**d, "no_such_field": 1}, f)
    with pytest.raises(checkpoint.CheckpointError, match="no_such_field"):
        checkpoint.load_config(run_dir)
    with open(path, "w") as f:
        f.write("{not json")
    with pytest.raises(checkpoint.CheckpointError, match="config.json"):
        checkpoint.load_config(run_dir)
    with pytest.raises(checkpoint.CheckpointError, match="config.json"):
        checkpoint.load_config(os.path.dirname(run_dir) + "/missing")


def _tiny_state():
    return {"w": jnp.arange(6.0).reshape(2, 3), "n": jnp.int32(7)}


def test_checkpoint_stores_and_checks_its_config(tmp_path):
    d = str(tmp_path)
    state = _tiny_state()
    checkpoint.save(d, 10, state, {"round": 1, "config": dataclasses.asdict(OFFICIAL)})
    target = {"w": jnp.zeros((2, 3)), "n": jnp.int32(0)}
    # a safe difference restores
    restored, meta = checkpoint.restore(
        d, target, config=dataclasses.replace(OFFICIAL, total_env_steps=1))
    np.testing.assert_array_equal(restored["w"], state["w"])
    assert int(restored["n"]) == 7 and meta["round"] == 1
    with pytest.raises(ValueError, match="cost_form: 'official' in checkpoint .*'paper' now"):
        checkpoint.restore(d, target, config=dataclasses.replace(OFFICIAL, cost_form="paper"))


# A restore that orbax abandons on garbage leaves its other shard reads un-awaited; they are
# collected at the end of this test (not in whichever test the garbage collector picks next).
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    d = str(tmp_path)
    path = checkpoint.save(d, 10, _tiny_state(), {"round": 1})
    target = _tiny_state()
    with open(path + ".json", "w") as f:
        f.write("{truncated")
    with pytest.raises(checkpoint.CheckpointError, match=f"checkpoint '{path}' cannot be"):
        checkpoint.restore(d, target)
    path = checkpoint.save(d, 20, _tiny_state(), {"round": 2})
    for root, _, files in os.walk(path):
        for name in files:
            p = os.path.join(root, name)
            if os.path.getsize(p) > 0 and "manifest" not in name:
                with open(p, "wb") as f:
                    f.write(b"garbage")
    with pytest.raises(checkpoint.CheckpointError, match=f"checkpoint '{path}' cannot be"):
        checkpoint.restore(d, target)
    # the failed restore leaves orbax's shard reads unreferenced: freed here, their warning
    # does not land in whichever test runs next
    gc.collect()


def test_checkpoint_of_other_shapes_or_leaves_is_named_before_reading(tmp_path):
    """Compared with the saved metadata before orbax reads anything (a restore into other
    shapes would fail part-way, its other reads left pending)."""
    d = str(tmp_path)
    good = checkpoint.save(d, 30, _tiny_state(), {"round": 3})
    with pytest.raises(checkpoint.CheckpointError, match=_re(
            f"checkpoint '{good}' does not match the run: shapes (leaf, checkpoint, run) "
            "[('w', (2, 3), (3, 3))]")):
        checkpoint.restore(d, {"w": jnp.zeros((3, 3)), "n": jnp.int32(0)})
    with pytest.raises(checkpoint.CheckpointError, match=_re(
            "does not match the run: leaves only in the checkpoint ['n'] leaves only in the "
            "run ['m']")):
        checkpoint.restore(d, {"w": jnp.zeros((2, 3)), "m": jnp.int32(0)})


def _re(s):
    import re

    return re.escape(s)


def test_sweep_resume_takes_the_saved_flags(tmp_path):
    """A sweep's --resume takes its saved config, seeds and grid as the flags' defaults; a flag
    given still wins (the checkpoint's config check judges it later); a sweep directory without
    sweep.json keeps the flags as given; a corrupt one is an error naming the file."""
    from experiments import sweep as sweep_cli

    d = str(tmp_path / "sweep")
    sweep_cli.save_sweep(d, OFFICIAL, 3, ("lr=1e-4,3e-4",))
    assert sweep_cli.load_sweep(d) == (OFFICIAL, 3, ("lr=1e-4,3e-4",))
    args = sweep_cli.parse(["--resume", d])
    assert (args.seeds, args.grid, args.resume) == (3, ("lr=1e-4,3e-4",), d)
    assert train_cli.config_of(args) == OFFICIAL
    args = sweep_cli.parse(["--resume", d, "--total-env-steps", "80000"])
    assert train_cli.config_of(args) == dataclasses.replace(OFFICIAL, total_env_steps=80_000)
    assert args.seeds == 3
    bare = str(tmp_path / "old")
    os.makedirs(bare)
    assert sweep_cli.load_sweep(bare) is None
    assert sweep_cli.parse(["--resume", bare]).seeds == sweep_cli.Args().seeds
    with open(os.path.join(d, sweep_cli.SWEEP_FILE), "w") as f:
        f.write("{not json")
    with pytest.raises(checkpoint.CheckpointError, match="sweep.json"):
        sweep_cli.parse(["--resume", d])


def test_logger_resume_drops_rows_past_the_checkpoint(tmp_path):
    """Resumed from its checkpoint at 300 env steps, a run's logs keep the rows up to 300 and
    no end-of-run evaluation row; the rows a dead run wrote after that checkpoint (and a line it
    cut short) go, in the JSONL and the CSV alike; new rows follow under the same header."""
    d = str(tmp_path)
    rows = [{"env_steps": 100 * i, "a": float(i), "goals": [[i, i]]} for i in range(1, 6)]
    log = train_cli.Logger(d)
    for r in rows:
        log.write(r)
    log.write({**rows[-1], "b": 9.0, "final": True})
    log.close()
    with open(os.path.join(d, "metrics.jsonl"), "a") as f:
        f.write('{"env_steps": 600, "a"')  # a dying run's last, half-written line
    with open(os.path.join(d, "metrics.csv"), "a") as f:
        f.write("6.0,60")
    log = train_cli.Logger(d, resume_step=300)
    log.write({"env_steps": 400, "a": 40.0, "goals": []})
    log.close()
    with open(os.path.join(d, "metrics.jsonl")) as f:
        assert [json.loads(line) for line in f] == rows[:3] + [
            {"env_steps": 400, "a": 40.0, "goals": []}]
    with open(os.path.join(d, "metrics.csv")) as f:
        assert f.read().splitlines() == ["a,env_steps", "1.0,100", "2.0,200", "3.0,300",
                                         "40.0,400"]
    # TensorBoard: the resumed run's event file starts with a restart mark at 301, which makes
    # TensorBoard drop the dead run's events at 400 and 500 (read here from the raw records).
    from tensorboardX.proto.event_pb2 import Event, SessionLog

    def events(path):
        with open(path, "rb") as f:
            data = f.read()
        out, i = [], 0
        while i < len(data):  # TFRecord: length (u64), its crc (u32), payload, its crc (u32)
            n = int.from_bytes(data[i:i + 8], "little")
            out.append(Event.FromString(data[i + 12:i + 12 + n]))
            i += 16 + n
        return out

    tb = os.path.join(d, "tb")
    first, second = (events(os.path.join(tb, n)) for n in sorted(os.listdir(tb)))
    assert sorted({e.step for e in first if e.HasField("summary")}) == [100, 200, 300, 400, 500]
    mark = [e for e in second if e.HasField("session_log")]
    assert [(e.step, e.session_log.status) for e in mark] == [(301, SessionLog.START)]
    assert [e.step for e in second if e.HasField("summary")] == [400]


@pytest.mark.slow
def test_sweep_resume_after_a_lost_checkpoint(tmp_path):
    """A sweep whose last checkpoint was lost resumes from the one before: each member's log
    then holds every round once, as the uninterrupted run wrote it; the summary's steps to 0.9
    and wall-clock carry the earlier call's (here a first success at 400 steps written into
    the checkpoint's metadata, as an earlier call that saw it would have)."""
    import shutil

    from experiments import sweep as sweep_cli
    from tests.test_trainer import TINY

    out = str(tmp_path / "sw")
    per_round = TINY.num_envs * 100
    config = resolve(dataclasses.replace(TINY, total_env_steps=3 * per_round,
                                         checkpoint_every=per_round))
    summary = sweep_cli.run_program(config, [{}], 2, out, progress=False)
    logs = sorted(d for d in os.listdir(out) if d.startswith("00"))
    first = {}
    for d, row in zip(logs, summary, strict=True):
        with open(os.path.join(out, d, "metrics.jsonl")) as f:
            first[d] = [json.loads(line) for line in f]
        # every round once, then the summary's final evaluation
        assert [(r["env_steps"], r.get("final", False)) for r in first[d]] == [
            (per_round, False), (2 * per_round, False), (3 * per_round, False),
            (3 * per_round, True)]
        assert first[d][-1]["eval/success_rate"] == row["final_success"]
        # the member's config.json is a run's config (its own seed), its setting beside it
        assert checkpoint.load_config(os.path.join(out, d)) == dataclasses.replace(
            config, seed=config.seed + logs.index(d))
        with open(os.path.join(out, d, sweep_cli.HPARAMS_FILE)) as f:
            assert json.load(f) == {}
    root = os.path.join(out, "checkpoints")
    shutil.rmtree(os.path.join(root, str(3 * per_round)))
    os.remove(os.path.join(root, f"{3 * per_round}.json"))
    meta_path = os.path.join(root, f"{2 * per_round}.json")
    with open(meta_path) as f:
        meta = json.load(f)
    n = meta["members"]  # 2 seeds, padded to the host devices
    assert meta["reached"] == [None] * n and meta["wall_s"] > 0
    # the progress bar's last eval success per member, as the logs have it at that step
    for i, d in enumerate(logs):
        evals = [r["eval/success_rate"] for r in first[d]
                 if r["env_steps"] <= 2 * per_round and "eval/success_rate" in r]
        assert evals and meta["success"][i] == evals[-1]
    meta["reached"], meta["wall_s"] = [per_round] + [None] * (n - 1), 1e4
    with open(meta_path, "w") as f:
        json.dump(meta, f)
    rows = sweep_cli.run_program(config, [{}], 2, out, resume=True, progress=False)
    assert [r["steps_to_0.9"] for r in rows] == [per_round, None]
    assert all(r["wall_s"] > 1e4 for r in rows)
    for d in logs:
        with open(os.path.join(out, d, "metrics.jsonl")) as f:
            again = [json.loads(line) for line in f]
        # the lost round once more, then one final evaluation (the first call's was dropped)
        assert [r["env_steps"] for r in again] == [per_round, 2 * per_round, 3 * per_round,
                                                   3 * per_round]
        drop = lambda r: {k: v for k, v in r.items() if k != "wall_s"}  # noqa: E731
        assert [drop(r) for r in again] == [drop(r) for r in first[d]]
        assert again[2]["wall_s"] > 1e4  # the run's clock goes on from the earlier calls'


@pytest.mark.slow
def test_sweep_with_evaluations_inside_collect_matches_the_default(tmp_path):
    """A 2-seed sweep with eval_with_collect against the same sweep without it (CPU): every
    training row equal bit for bit, each policy both evaluate (after round 0 and at the end)
    giving the same success and distance (to 1e-5: round 1 does not propose, so its collect
    draws the evaluation's starts from the key `evaluate` had), each evaluation logged at the
    env steps of the policy it measured, and the summary's steps to 0.9 and final success the
    same."""
    from experiments import sweep as sweep_cli
    from experiments.records import evaluations, load_records
    from tests.test_trainer import TINY

    per_round = TINY.num_envs * 100
    base = resolve(dataclasses.replace(TINY, total_env_steps=3 * per_round, goal_every_rounds=2))
    runs = {}
    for fused in (False, True):
        out = str(tmp_path / f"fused{fused}")
        config = dataclasses.replace(base, eval_with_collect=fused)
        summary = sweep_cli.run_program(config, [{}], 2, out, progress=False)
        members = sorted(d for d in os.listdir(out) if d.startswith("00"))
        runs[fused] = summary, [load_records(os.path.join(out, d)) for d in members]
    (s_apart, apart), (s_fused, fused) = runs[False], runs[True]
    assert [(r["steps_to_0.9"], r["final_success"]) for r in s_apart] == [
        (r["steps_to_0.9"], r["final_success"]) for r in s_fused]
    for a, f in zip(apart, fused, strict=True):
        train = [{k: v for k, v in r.items() if not k.startswith("eval/") and k != "wall_s"}
                 for r in a if not r.get("final")]
        assert train == [{k: v for k, v in r.items() if not k.startswith("eval/")
                          and k != "wall_s"} for r in f if not r.get("final")]
        ev_a = {s: r for s, r in evaluations(a)}
        ev_f = {s: r for s, r in evaluations(f)}
        # after round 0 and at the end (apart: in round 2's row, repeated by the final one);
        # fused: the initial policy too, and round 0's end inside round 1's collect
        assert sorted(ev_a) == [per_round, 3 * per_round]
        assert sorted(ev_f) == [0, per_round, 3 * per_round]
        assert ev_f[per_round]["round"] == 1 and ev_f[3 * per_round].get("final")
        for s in ev_a:
            for k in ("eval/success_rate", "eval/final_dist"):
                assert ev_f[s][k] == pytest.approx(ev_a[s][k], abs=1e-5), (s, k)


@pytest.mark.slow
def test_time_boxed_sweep_with_evaluations_inside_collect_logs_the_whole_run(tmp_path):
    """With eval_with_collect, a stop at the time limit skips the final evaluation: no
    `final` record, the summary's final success is the last logged evaluation (here the
    initial policy's, inside round 0's collect); resumed, each member's log equals the
    uninterrupted run's record for record (wall-clock aside), so no evaluation is lost, and
    so do the summary rows."""
    from experiments import sweep as sweep_cli
    from experiments.records import load_records
    from tests.test_trainer import TINY

    per_round = TINY.num_envs * 100
    config = resolve(dataclasses.replace(TINY, total_env_steps=3 * per_round,
                                         eval_with_collect=True))
    whole_dir, boxed_dir = str(tmp_path / "whole"), str(tmp_path / "boxed")
    whole = sweep_cli.run_program(config, [{}], 2, whole_dir, progress=False)
    boxed = sweep_cli.run_program(config, [{}], 2, boxed_dir, progress=False, time_limit_s=0.0)
    members = sorted(d for d in os.listdir(boxed_dir) if d.startswith("00"))
    for d, row in zip(members, boxed, strict=True):
        records = load_records(os.path.join(boxed_dir, d))
        assert [(r["env_steps"], r.get("final", False)) for r in records] == [(per_round, False)]
        assert records[0]["eval/env_steps"] == 0
        assert row["final_success"] == records[0]["eval/success_rate"]
    resumed = sweep_cli.run_program(config, [{}], 2, boxed_dir, resume=True, progress=False)
    drop = lambda r: {k: v for k, v in r.items() if k != "wall_s"}  # noqa: E731
    for d in members:
        want = [drop(r) for r in load_records(os.path.join(whole_dir, d))]
        assert [drop(r) for r in load_records(os.path.join(boxed_dir, d))] == want
        assert [r["env_steps"] for r in want] == [per_round, 2 * per_round, 3 * per_round,
                                                  3 * per_round]
    keep = ("member", "seed", "final_success", "steps_to_0.9", "failed")
    assert [{k: r[k] for k in keep} for r in resumed] == [{k: r[k] for k in keep} for r in whole]
