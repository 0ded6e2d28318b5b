"""The trainer: schedule arithmetic, config validation, one full jitted round with tiny sizes,
and a checkpoint/resume round trip that must continue bit-identically."""

import dataclasses
import gc
from unittest import mock

import jax
import numpy as np
import pytest

from outpace_jax import checkpoint, curriculum
from outpace_jax.config import TrainConfig, resolve
from outpace_jax.trainer import Program, Runner, make_env, schedule

TINY = TrainConfig(
    env="PointUMaze", num_envs=4, num_goals=4, goal_every_rounds=1, pool_trajectories=8,
    seed_steps=400,
    utd=0.04, batch_size=32, sac_hidden=(32, 32), buffer_capacity=4000, post_capacity=2000,
    bf_capacity=2000, f_hidden=(16,), f_ensemble=2, f_batch=32, f_every=400, f_steps=2,
    cnml_hidden=(32,), cnml_points=16, cnml_outer_points=32, cnml_every=800,
    cnml_first_step=400, cnml_first_epochs=1, num_outcomes=16, eval_episodes=2,
    eval_every=800, total_env_steps=1200, explore_filter_step=400,
)


def naive_counts(config, n_rounds):
    """Per-step loop over the reference schedule: at step t, the first f_φ block and the
    first meta-NML epochs at seed_steps // 2; from the seed steps on, a block when
    t % f_every == 0 and an epoch when t % cnml_every == 0."""
    c = resolve(config)
    per = c.num_envs * 100
    out = []
    for r in range(n_rounds):
        f = cn = 0
        for t in range(r * per, (r + 1) * per):
            f += (t == c.seed_steps // 2) + (t >= c.seed_steps and t % c.f_every == 0)
            cn += ((t == c.seed_steps // 2) * c.cnml_first_epochs
                   + (t >= c.seed_steps and t % c.cnml_every == 0))
        ev = any(t % c.eval_every == 0 for t in range(r * per, (r + 1) * per))
        out.append((f * c.f_steps, cn, ev))
    return out


@pytest.mark.parametrize("num_envs", [20, 7, 1])
def test_schedule_matches_per_step_loop(num_envs):
    config = TrainConfig(num_envs=num_envs)
    n = 40 * 20 // num_envs
    want = naive_counts(config, n)
    got = [(s.f_steps, s.cnml_epochs, s.evaluate) for s in
           (schedule(config, r) for r in range(n))]
    assert got == want
    assert sum(w[1] for w in want) > 3 and sum(w[0] for w in want) > 10
    first = schedule(config, 0)
    assert first.random_actions and first.sac_updates == 0 and not first.propose
    later = schedule(config, 2000 // num_envs + 1)
    assert not later.random_actions and later.sac_updates == num_envs * 100


@pytest.mark.parametrize("field,value,match", [
    ("env", "PointZMaze", "PointZMaze"),
    ("num_envs", -1, "num_envs"),
    ("batch_size", 0, "batch_size"),
    ("future_p", 1.5, "future_p"),
    ("matcher", "greedy", "matcher"),
])
def test_bad_config_names_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(TrainConfig(), **{field: value})


def test_env_options_reach_the_env():
    assert make_env(TrainConfig(env_options=("horizon=7",))).horizon == 7


def test_more_goals_than_pool_raises():
    with pytest.raises(ValueError, match="num_goals=30.*pool_trajectories=8"):
        Program(dataclasses.replace(TINY, num_goals=30))


@pytest.fixture(scope="module")
def runner():
    return Runner(Program(TINY))


def run_rounds(runner, state, rounds):
    out = []
    for r in rounds:
        state, m = runner.train_round(state, schedule(TINY, r))
        out.append({k: np.asarray(v) for k, v in m.items()})
    return state, out


def test_rounds_run_and_resume_bit_identical(runner, tmp_path):
    prog = runner.program
    # Host copies of what is compared across rounds (train_round donates its input state).
    snap = lambda s: jax.device_get((s.potential.params, s.sac.actor_params,
                                     s.sac.critic_params, s.goals, s.pool))
    state = runner.init(jax.random.PRNGKey(0), prog.default_hparams())
    s_init = snap(state)
    state, ms0 = run_rounds(runner, state, [0])
    s0 = snap(state)
    state, ms1 = run_rounds(runner, state, [1])
    s1 = snap(state)
    ms = ms0 + ms1
    # Round 1 proposes from the pool that round 0 filled: every goal is one of its candidate
    # states (of a trajectory that moved), not a made-up point.
    pool0 = s0[4]
    cands = np.asarray(curriculum.candidate_states(pool0, prog.candidate_stride))
    cands = cands[np.asarray(pool0.valid)].reshape(-1, cands.shape[-1])
    assert not np.array_equal(s1[3], s0[3])
    for g in s1[3]:
        assert np.any(np.all(cands == g[None], axis=-1)), g
    # f_φ trains in round 0, SAC (after the seed steps) in round 1: their parameters move then.
    moved = lambda a, b: any(not np.array_equal(x, y) for x, y in
                             zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))
    assert moved(s_init[0], s0[0])
    assert not moved(s_init[1], s0[1])
    assert moved(s0[1], s1[1]) and moved(s0[2], s1[2])
    # round 0: random actions and f_φ; round 1: SAC updates and the first meta-NML epoch
    assert "f/loss" in ms[0] and "sac/critic_loss" not in ms[0]
    assert "sac/critic_loss" in ms[1] and "cnml/meta_loss" in ms[1]
    assert "eval/success_rate" in ms[0] and "curriculum/cost" in ms[1]
    for m in ms:
        for k, v in m.items():
            assert np.all(np.isfinite(v)), k
    assert int(state.env_steps) == 800
    assert int(state.pool.valid.sum()) > 0  # random actions move the point
    checkpoint.save(str(tmp_path), 800, state, {"round": 2})
    _, cont = run_rounds(runner, state, [2])
    fresh = runner.init(jax.random.PRNGKey(1), prog.default_hparams())
    restored, meta = checkpoint.restore(str(tmp_path), fresh)
    assert meta["round"] == 2
    # The restored state runs the programs the fresh one compiled (same placement): no
    # piece compiles again.
    pieces = runner.pieces(schedule(TINY, 2).sac_updates, TINY.f_steps)
    pieces["evaluate"] = runner._eval  # the piece's own jitted function, not its wrapper
    compiled = {k: f._cache_size() for k, f in pieces.items()}
    _, again = run_rounds(runner, restored, [2])
    assert {k: pieces[k]._cache_size() for k in compiled} == compiled
    assert cont[0].keys() == again[0].keys()
    for k in cont[0]:
        np.testing.assert_array_equal(cont[0][k], again[0][k], err_msg=k)


# orbax's abandoned shard reads are collected here (see tests/test_resume.py's corrupt test)
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_checkpoint_raises(runner, tmp_path):
    state = runner.init(jax.random.PRNGKey(0), runner.program.default_hparams())
    path = checkpoint.save(str(tmp_path), 5, state, {"round": 1})
    import pathlib

    for f in pathlib.Path(path).rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "manifest" not in f.name:
            f.write_bytes(b"garbage")
    with pytest.raises(checkpoint.CheckpointError, match=str(5)):
        checkpoint.restore(str(tmp_path), state)
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.restore(str(tmp_path / "nothing"), state)
    # a step that was never saved names itself and the steps there are
    with pytest.raises(checkpoint.CheckpointError, match=r"step 6 .*there are \[5\]"):
        checkpoint.restore(str(tmp_path), state, step=6)
    # the failed restore leaves orbax's shard reads unreferenced: freed here, their warning
    # does not land in whichever test runs next
    gc.collect()


@pytest.mark.slow
def test_short_cpu_run_moves_curriculum_away_from_start(tmp_path):
    """`make train`'s demo for 20k env steps: the curriculum goals leave the start region."""
    from experiments.train import train
    from outpace_jax.config import cpu_demo

    config = dataclasses.replace(cpu_demo(TrainConfig(seed=0)), total_env_steps=20_000,
                                 eval_every=20_000)
    train(config, run_dir=str(tmp_path), progress=False)
    import json

    rows = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    dist = [r["train/goal_from_start"] for r in rows if "train/goal_from_start" in r]
    assert dist[0] < 1.0  # the first goals sit at the start
    assert np.mean(dist[-3:]) > dist[0] + 3.0, dist
    assert (tmp_path / "curriculum.png").exists() and (tmp_path / "heatmaps.png").exists()
    # the last checkpoint carries the progress bar's last eval success for a resume
    evals = [r["eval/success_rate"] for r in rows
             if "eval/success_rate" in r and not r.get("final")]
    assert evals and checkpoint.latest_meta(str(tmp_path))["success"] == evals[-1]


def test_batched_init_on_one_cpu_device_does_not_hang():
    """Vmapping init over members once hung a one-device CPU process forever (jaxlib's batched
    LAPACK QRs deadlock its thread pool: see `networks`). Conftest forces 4 host devices, which
    hides it, so this runs in a child with XLA's defaults, pinned to two cores, on the sizes
    that hung: two members of the `cpu_demo` nets (the tests' TINY nets did not hang)."""
    import os
    import subprocess
    import sys

    child = """if True:
        import os
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:2])
        import jax
        import numpy as np
        from outpace_jax.config import TrainConfig, cpu_smoke
        from outpace_jax.trainer import Program, Runner
        config = cpu_smoke(TrainConfig())
        program = Program(config)
        hp = jax.tree.map(lambda x: np.stack([x, x]), program.default_hparams())
        state = Runner(program, batched=True).init(jax.random.split(jax.random.PRNGKey(0), 2), hp)
        print(jax.device_count(), int(state.env_steps.sum()), state.main.obs.shape[0])
    """
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        out = subprocess.run([sys.executable, "-c", child], cwd=root, env=env, timeout=240,
                             capture_output=True, text=True)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"batched init hung on one CPU device (killed after {e.timeout} s)")
    assert out.returncode == 0, out.stderr[-3000:]
    # the last line: importing mujoco.mjx prints warp notices first
    assert out.stdout.strip().splitlines()[-1].split() == ["1", "0", "2"], out.stdout


@pytest.mark.slow
def test_nan_reset_inside_an_episode_cuts_its_trajectory():
    """An env whose physics guard restarts it mid-episode (metrics["nan_physics"] grows, as the
    Ant's does) must not leave a transition across the jump in any buffer, nor the trajectory
    in the curriculum pool."""
    import jax.numpy as jnp

    from envs_mjx.point_maze import PointMazeEnv

    class Jumpy(PointMazeEnv):
        """Every env jumps by 3 in x at its 7th step (transition t = 6) when `jump` is set."""

        jump = True

        def reset_with_goal(self, rng, goal):
            s = super().reset_with_goal(rng, goal)
            return s.replace(metrics={**s.metrics, "nan_physics": jnp.zeros(())})

        def step(self, state, action):
            new = super().step(state, action)
            bad = (new.info["t"] == 7) & self.jump
            ag = new.info["achieved_goal"] + jnp.where(bad, 3.0, 0.0) * jnp.array([1.0, 0.0])
            return new.replace(
                info={**new.info, "achieved_goal": ag},
                metrics={**new.metrics,
                         "nan_physics": state.metrics["nan_physics"] + bad.astype(jnp.float32)})

    counts = {}
    for jump in (True, False):
        prog = Program(dataclasses.replace(TINY, num_envs=2))
        prog.env = Jumpy("PointUMaze")
        prog.env.jump = jump
        state = prog.init(jax.random.PRNGKey(0), prog.default_hparams())
        state, m = jax.jit(lambda s, p=prog: p.collect(s, True))(state)
        counts[jump] = (float(m["train/cut_episodes"]),
                        int(state.main.size) + int(state.post.size), int(state.pool.valid.sum()))
        for name in ("main", "post", "bf"):
            buf = getattr(state, name)
            n = int(buf.size)
            step = np.linalg.norm(np.asarray(buf.next_ag[:n] - buf.ag[:n]), axis=-1)
            assert step.max(initial=0.0) < 2.0, name  # no transition bridges the jump
    assert counts[True] == (2.0, 2 * 6, 0)  # transitions 0..5 of each episode, no pool entry
    assert counts[False][:2] == (0.0, 2 * 100) and counts[False][2] > 0


def test_main_post_split_falls_at_the_first_success(runner):
    """collect: each episode's main-buffer segment ends with the transition that first reaches
    its curriculum goal (or at T), and the post-success buffer holds the rest."""
    import jax.numpy as jnp

    prog = runner.program
    state = runner.init(jax.random.PRNGKey(3), prog.default_hparams())
    # goals two units from the start: random walks reach some of them, not all
    goals = jnp.tile(jnp.array([[2.0, 0.0]]), (TINY.num_goals, 1))
    # placed like the rest of the state, so round 0 runs the programs already compiled
    state = state.replace(goals=jax.device_put(goals, state.goals.sharding))
    state, m = runner.train_round(state, schedule(TINY, 0))  # round 0: one random collect
    main, post = state.main, state.post
    e = TINY.num_envs
    n_main, n_post = int(main.size), int(post.size)
    n_reached = round(float(m["train/curriculum_success"]) * e)
    assert 0 < n_reached < e
    assert n_main + n_post == e * 100
    hit = np.linalg.norm(np.asarray(main.next_ag[:n_main] - main.goal[:n_main]), axis=-1) <= 0.5
    last = np.asarray(main.remaining[:n_main]) == 0
    assert not np.any(hit & ~last)  # no success before a segment's end
    assert int(np.sum(last)) == e and int(np.sum(hit & last)) == n_reached
    # the post-success part: T − (first success + 1) transitions of each reaching episode
    seg_len = np.diff(np.concatenate([[-1], np.flatnonzero(last)]))
    assert n_post == sum(100 - n for n, h in zip(seg_len, hit[last], strict=True) if h)


def test_probe_reward_sources_match_the_reward_formula(runner):
    """The `--rewards` probe's rows: each reward is the config's form of the f values it
    reports (SPEC's formulas, written out here), each goal is a stored goal or, relabelled, an
    achieved goal of the main buffer, and each age is the row's: the slot `age` transitions
    back from the write pointer holds the row's achieved goal."""
    from experiments.probe_curriculum import reward_sources

    prog = runner.program
    state = runner.init(jax.random.PRNGKey(0), prog.default_hparams())
    state, _ = run_rounds(runner, state, [0, 1])
    src = reward_sources(prog, state, jax.random.PRNGKey(3), 64)
    f, hp, form = state.potential, state.hp, prog.config.reward_form
    m, std = float(hp.reward_margin), float(f.stat_std)
    ref = float(f.stat_max) if form == "official" else src["f_goal"]
    want = src["f_next"] - (ref + m)
    if form != "paper":
        want = want / (2.0 * (std + 0.1))
    want = np.minimum(want, float(hp.reward_max))
    np.testing.assert_allclose(src["reward"], want, rtol=1e-5, atol=1e-6)
    size = int(state.main.size)
    achieved = np.asarray(state.main.next_ag)[:size]
    stored = np.asarray(state.main.goal)[:size]
    for g, rel in zip(src["goal"], src["relabelled"], strict=True):
        assert np.any(np.all((achieved if rel else stored) == g, axis=1)), (g, rel)
    assert src["relabelled"].any() and not src["relabelled"].all()
    assert np.all((src["age"] >= 1) & (src["age"] <= size)), src["age"]
    slot = (int(state.main.ptr) - src["age"]) % state.main.capacity
    np.testing.assert_array_equal(np.asarray(state.main.next_ag)[slot], src["next_ag"])


def _eval_policies(config, n_rounds):
    """Env steps of the policies the rounds of a run evaluate (from `schedule`): after a round
    at its end, or inside a collect at the round's start."""
    per = config.num_envs * 100
    steps = set()
    for r in range(n_rounds):
        plan = schedule(config, r)
        if plan.evaluate:
            steps.add((r + 1) * per)
        if plan.evaluate_in_collect:
            steps.add(r * per)
    return steps


@pytest.mark.parametrize("num_envs,eval_every", [(1, 2000), (3, 2000), (7, 1000), (30, 2000)])
def test_evaluations_inside_collect_measure_the_same_policies(num_envs, eval_every):
    """eval_with_collect moves each evaluation into the next round's collect: the policies
    evaluated (by env steps) are those of the default schedule (the ends of the rounds that
    hold a multiple of eval_every, counted step by step here), the initial one added, the last
    round's left to the run's final evaluation."""
    apart = TrainConfig(num_envs=num_envs, eval_every=eval_every)
    fused = dataclasses.replace(apart, eval_with_collect=True)
    per = num_envs * 100
    for n in (600 // num_envs, 600 // num_envs + 1):
        want = {(r + 1) * per for r in range(n)
                if any(t % eval_every == 0 for t in range(r * per, (r + 1) * per))}
        assert _eval_policies(apart, n) == want
        assert _eval_policies(fused, n) == (want - {n * per}) | {0}
        assert not any(schedule(fused, r).evaluate for r in range(n))


def test_evaluation_inside_collect_is_the_evaluation_and_leaves_training_alone(runner):
    """collect(evaluate=True) (CPU): the training part of the round, every leaf of the state
    and every train/ metric, equals a collect without it bit for bit, and the evaluation equals
    `evaluate` of the state the collect started from (the same episodes in a larger batch of
    env steps: equal to float32 rounding)."""
    prog = runner.program
    state = runner.init(jax.random.PRNGKey(4), prog.default_hparams())
    state, _ = run_rounds(runner, state, [0, 1])  # a trained policy that sometimes succeeds
    start = jax.device_get(state)
    ev = jax.device_get(runner.evaluate(state))
    # the runner's own programs (they donate their input: each gets a copy)
    plain, m_plain = jax.device_get(runner._collect(False, False, 0)(jax.device_put(start)))
    fused, m_fused = jax.device_get(runner._collect(False, True, 0)(jax.device_put(start)))
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(fused), strict=True):
        np.testing.assert_array_equal(a, b)
    assert set(m_fused) == set(m_plain) | set(ev)
    for k in m_plain:
        np.testing.assert_array_equal(m_plain[k], m_fused[k], err_msg=k)
    for k in ev:
        np.testing.assert_allclose(m_fused[k], ev[k], rtol=1e-5, atol=1e-5, err_msg=k)
    assert float(m_fused["eval/env_steps"]) == int(start.env_steps) == 800


def test_precompile_compiles_each_piece_of_the_rounds_once_up_front():
    """`Runner.precompile` compiles exactly the distinct pieces the plans call (read off the
    plans' fields here), side by side, and then the rounds and the final evaluation compile
    nothing; their numbers equal those of a runner that compiles as it goes, bit for bit."""
    compiles = []

    def listener(name, secs, **kw):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(secs)

    plans = [schedule(TINY, r) for r in range(3)]
    want = {("evaluate",)}  # the final evaluation, asked for below
    for p in plans:
        want |= {("collect", p.random_actions, p.evaluate_in_collect,
                  p.sac_updates if p.sac_in_collect else 0)}
        want |= {("propose",)} if p.propose else set()
        want |= {("sac", p.sac_updates)} if p.sac_updates and not p.sac_in_collect else set()
        want |= {("f", p.f_steps)} if p.f_steps else set()
        want |= {("cnml",)} if p.cnml_epochs else set()
        want |= {("evaluate",)} if p.evaluate else set()
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        runner = Runner(Program(TINY))
        hp = runner.program.default_hparams()
        state = runner.init(jax.random.PRNGKey(0), hp)
        before = len(compiles)
        with pytest.raises(ValueError, match="threads=0"):
            runner.precompile(state, plans, threads=0)
        assert runner.precompile(state, plans, evaluate=True, threads=2) == len(want) >= 5
        assert len(compiles) - before == len(want)
        before = len(compiles)
        state, ms = run_rounds(runner, state, range(3))
        final = jax.device_get(runner.evaluate(state))
        assert len(compiles) == before
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    lazy = Runner(Program(TINY))
    state2, ms2 = run_rounds(lazy, lazy.init(jax.random.PRNGKey(0), hp), range(3))
    for m, m2 in zip(ms + [final], ms2 + [jax.device_get(lazy.evaluate(state2))], strict=True):
        assert m.keys() == m2.keys()
        for k in m:
            np.testing.assert_array_equal(m[k], m2[k], err_msg=k)


def test_probe_path_table(runner, capsys):
    """The `--path` probe's printout, read back: each corridor bin counts the candidates and
    main-buffer achieved goals whose path position lies in it (a loop over the points here),
    with the candidates' mean and max p; the centre line is sampled every half cell from 0 to
    the corridor's length, the anchored v is 0 at the start (−f(s₀, s₀) + f(s₀, s₀)); the goals'
    positions are the state's goals'."""
    from experiments.probe_curriculum import (
        PATH_BIN,
        maze_corridor,
        path_position,
        print_path,
        valid_candidates,
    )

    prog = runner.program
    state = runner.init(jax.random.PRNGKey(0), prog.default_hparams())
    st, _ = run_rounds(runner, state, [0, 1])
    cand = valid_candidates(prog, st)
    assert len(cand) > 0
    key = jax.random.PRNGKey(5)
    p = np.asarray(prog.p_cnml(st, jax.numpy.asarray(cand), key))
    capsys.readouterr()
    print_path(prog, st, cand, p, key, {})
    out = capsys.readouterr().out.splitlines()
    line = maze_corridor(prog.env, prog.config.env, "--path")
    total = sum(np.linalg.norm(b - a) for a, b in zip(line[:-1], line[1:], strict=True))
    assert out[0] == f"path from the start to the final goal: {total:.0f} units"
    rows = [r.strip("|").split("|") for r in out if r.startswith("| ") and "–" in r]
    at = path_position(line, cand)
    buf = path_position(line, np.asarray(st.main.ag)[:int(st.main.size)])
    seen_cand = seen_buf = 0
    for row in rows:
        lo = float(row[0].split("–")[0])
        in_bin = [i for i, x in enumerate(at) if lo <= x < lo + PATH_BIN]
        n_buf = sum(1 for x in buf if lo <= x < lo + PATH_BIN)
        assert int(row[1]) == len(in_bin) and int(row[4]) == n_buf, (row, len(in_bin), n_buf)
        if in_bin:
            assert float(row[2]) == pytest.approx(np.mean(p[in_bin]), abs=5e-4)
            assert float(row[3]) == pytest.approx(np.max(p[in_bin]), abs=5e-4)
        seen_cand, seen_buf = seen_cand + len(in_bin), seen_buf + n_buf
    assert (seen_cand, seen_buf) == (len(cand), len(buf))  # no bin with points left out
    centre = next(r for r in out if r.startswith("on the centre line"))
    tokens = centre.split("): ", 1)[1].split(" ")  # "a:", "p,", "v,", "anchored v" per sample
    assert [float(a.rstrip(":")) for a in tokens[0::4]] == [
        float(f"{a:.0f}") for a in np.arange(0.0, total + 1e-9, PATH_BIN / 2)]
    assert float(tokens[3]) == 0.0, centre[:120]
    goals = next(r for r in out if r.startswith("goals' path positions, state:"))
    want = " ".join(f"{a:.1f}" for a in np.sort(path_position(line, np.asarray(st.goals))))
    assert goals.split(": ", 1)[1] == want


@pytest.mark.parametrize("precision,want", [("default", "DEFAULT"), ("highest", "HIGHEST"),
                                            ("BF16_BF16_F32", "bf16 x1 -> f32")])
def test_cnml_precision_reaches_meta_nml_matmuls(precision, want):
    """`cnml_precision` sets the precision of every matmul of meta-NML's prediction and of its
    meta-training epoch (read off the lowered programs: the precision, or the dot algorithm
    where one is named), and of nothing else: the collect, where the policy's matmuls keep the
    backend's default and the post-success exploration asks meta-NML, holds both."""
    import re

    # A GPU-only algorithm is rejected on the CPU at construction, but it lowers there.
    with mock.patch.object(jax, "default_backend", lambda: "gpu"):
        prog = Program(dataclasses.replace(TINY, cnml_precision=precision))
    st = prog.init(jax.random.PRNGKey(0), prog.default_hparams())

    def setting(dot: str) -> str:
        algo = re.search(r"algorithm = <lhs_precision_type = (\w+), rhs_precision_type = \w+, "
                         r"accumulation_type = (\w+), lhs_component_count = (\d+)", dot)
        if algo:
            return f"{algo[1]} x{algo[3]} -> {algo[2]}"
        return re.search(r"precision = \[(\w+), \w+\]", dot)[1]

    def precisions(fn, *args):
        text = jax.jit(fn).lower(*args).as_text()
        dots = re.findall(r"stablehlo\.dot_general[^\n]*", text)
        assert dots, "no matmul found"
        return {setting(d) for d in dots}

    q = jax.numpy.zeros((3, prog.G))
    assert precisions(prog.p_cnml, st, q, jax.random.PRNGKey(1)) == {want}
    assert precisions(prog.cnml_train, st) == {want}
    assert precisions(lambda s: prog.collect(s, False), st) == {"DEFAULT", want}


@pytest.mark.parametrize("precision", ["TF32_TF32_F32_X3", "BF16_BF16_F32"])
def test_cnml_gpu_only_precisions_rejected_on_cpu(precision):
    """XLA's CPU has no TF32 algorithm (a lowering would fail) and computes the bfloat16 one
    in float32 (a run would silently not be what it says): the trainer rejects both at
    construction, naming the value."""
    if jax.default_backend() != "cpu":
        pytest.skip("only the CPU backend lacks these algorithms")
    if precision == "BF16_BF16_F32":  # the reason: equal to true float32 bit for bit
        a = jax.random.normal(jax.random.PRNGKey(0), (64, 64))
        dot = lambda p: np.asarray(jax.jit(lambda x: jax.numpy.dot(x, x, precision=p))(a))  # noqa: E731
        np.testing.assert_array_equal(dot(precision), dot("highest"))
    with pytest.raises(ValueError, match=precision):
        Program(dataclasses.replace(TINY, cnml_precision=precision))
