"""experiments/roofline's FLOP counts against closed-form counts of the networks' dense layers,
against XLA's own cost analysis where that is right (code without loops), and its run-time
trip counts against loops whose trips are known by construction."""

from __future__ import annotations

import csv
import dataclasses

import jax
import jax.numpy as jnp
import pytest

from experiments import bench_trainer, roofline
from outpace_jax import sac
from outpace_jax.config import TrainConfig, cpu_smoke, resolve
from outpace_jax.trainer import Program, Runner, sac_updates_per_round

# Distinct widths, so that a layer counted with the wrong fan-in or fan-out shows.
HIDDEN = (16, 24, 32)
OBS, ACT, BATCH = 7, 3, 64


def _dense(sizes: tuple[int, ...], rows: int) -> int:
    """Forward matmul FLOPs of an MLP with layer sizes (in, h1, …, out) on `rows` rows:
    2·rows·fan_in·fan_out per layer."""
    return sum(2 * rows * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=False))


def _sac_closed_form(obs: int, act: int, hidden: tuple[int, ...], rows: int) -> tuple[int, int]:
    """(critic update, actor + α update) matmul FLOPs of `sac._critic_update` and
    `sac._actor_alpha_update` on a batch of `rows`.

    F_a = forward of the actor (obs → hidden → 2·act), F_c = forward of ONE critic
    (obs + act → hidden → 1), f1 = the first layer's share of a forward. A layer's backward is
    a weight gradient and an input gradient, each as costly as its forward; the input gradient of
    a first layer is skipped where its input is no function of what is differentiated.
    - critic: actor forward on s′ for a′ (F_a); target twins on (s′, a′) (2F_c); twins on (s, a)
      (2F_c); twins backward for their weights (2·(2F_c − f1_c)): 9F − 2f1 in all;
    - actor: actor forward on s (F_a); twins on (s, a(θ)) (2F_c); twins backward for their input
      only, the first layer's too since a depends on θ (2F_c); actor backward for its weights
      (2F_a − f1_a).
    """
    actor = (obs, *hidden, 2 * act)
    critic = (obs + act, *hidden, 1)
    fa, fc = _dense(actor, rows), _dense(critic, rows)
    f1a, f1c = _dense(actor[:2], rows), _dense(critic[:2], rows)
    return fa + 4 * fc + 2 * (2 * fc - f1c), 3 * fa - f1a + 4 * fc


def _sac_state_and_batch():
    """Abstract (shape-only) SAC state and batch: counting traces, it needs no values."""
    state = jax.eval_shape(lambda k: sac.init(k, sac.SACConfig(hidden=HIDDEN), OBS, ACT),
                           jax.random.PRNGKey(0))
    f32 = jnp.float32
    batch = sac.Transition(obs=jax.ShapeDtypeStruct((BATCH, OBS), f32),
                           action=jax.ShapeDtypeStruct((BATCH, ACT), f32),
                           reward=jax.ShapeDtypeStruct((BATCH,), f32),
                           next_obs=jax.ShapeDtypeStruct((BATCH, OBS), f32),
                           done=jax.ShapeDtypeStruct((BATCH,), f32))
    return state, batch


def test_one_critic_and_one_actor_update_match_the_closed_form():
    """Matmul FLOPs of one critic update and one actor + α update equal the dense-layer count
    exactly; elementwise work (biases, ReLUs, Adam) is counted but stays the minor part."""
    state, batch = _sac_state_and_batch()
    critic, actor = _sac_closed_form(OBS, ACT, HIDDEN, BATCH)
    key = jax.random.PRNGKey(2)
    got_c = roofline.count_fn(sac._critic_update, state, batch, key).flops
    got_a = roofline.count_fn(sac._actor_alpha_update, state, batch, key).flops
    assert got_c.matmul == pytest.approx(critic, rel=1e-9)
    assert got_a.matmul == pytest.approx(actor, rel=1e-9)
    for got in (got_c, got_a):
        assert 0 < got.other < 0.2 * got.matmul


def _sac_piece_count(n: int) -> tuple[roofline.Count, Program]:
    """Count of the trainer's SAC piece at n updates, tiny nets, sparse reward (so the batch's
    rewards need no f_φ forward: every matmul of the piece is SAC's own)."""
    cfg = dataclasses.replace(cpu_smoke(TrainConfig(env="PointUMaze", preset="official",
                                                    curriculum="none")),
                              sac_hidden=HIDDEN, batch_size=BATCH)
    program = Program(cfg)
    assert program.config.reward == "sparse"
    runner = Runner(program)
    state = jax.eval_shape(runner.init, jax.random.PRNGKey(0), program.default_hparams())
    count = roofline.count_jaxpr(jax.make_jaxpr(runner.pieces(n, 1)["sac"])(state))
    return count, program


@pytest.mark.parametrize("n", [4, 8])
def test_sac_piece_is_n_updates_with_the_actor_every_second(n):
    """The whole piece (a scan of n/2 trips over the unrolled period): n critic updates and n/2
    actor updates of the closed form, within 1% — a trip count off by 2 or by n is off by 50%
    or more, an actor counted on every update by ≥ 20%."""
    count, program = _sac_piece_count(n)
    critic, actor = _sac_closed_form(program.env.observation_size, program.A, HIDDEN, BATCH)
    assert count.flops.matmul == pytest.approx(n * critic + n // 2 * actor, rel=0.01)
    scans = [lp for lp in count.loops if lp.kind == "scan" and lp.depth == 0]
    assert [lp.per_run for lp in scans] == [n // 2]


def test_sac_piece_scales_linearly_with_its_updates():
    """Twice the updates, twice the FLOPs (2% for what runs once per call: the metrics)."""
    one, _ = _sac_piece_count(4)
    two, _ = _sac_piece_count(8)
    assert two.flops.total / one.flops.total == pytest.approx(2.0, rel=0.02)
    assert two.flops.matmul / one.flops.matmul == pytest.approx(2.0, rel=1e-9)


def test_matches_xla_cost_analysis_on_code_without_loops():
    """On one actor/target period of SAC (no loop: XLA's count is right there) the total is
    within 10% of XLA's (their conventions differ only for elementwise and integer work); the
    scan of 4 such periods is 4 periods."""
    state, batch = _sac_state_and_batch()
    key = jax.random.PRNGKey(3)

    def period(s, b, k):
        s, _ = sac._static_step(s, b, k, True, True)
        s, _ = sac._static_step(s, b, k, False, True)
        return s

    ours = roofline.count_fn(period, state, batch, key).flops.total
    xla = jax.jit(period).lower(state, batch, key).compile().cost_analysis()
    xla = xla[0] if isinstance(xla, list) else xla
    assert ours == pytest.approx(float(xla["flops"]), rel=0.10)

    batches = jax.tree.map(lambda x: jax.ShapeDtypeStruct((8, *x.shape), x.dtype), batch)
    block = roofline.count_fn(lambda s, b, k: sac.update_block(s, b, k)[0], state, batches, key)
    assert block.flops.matmul == pytest.approx(
        4 * roofline.count_fn(period, state, batch, key).flops.matmul, rel=1e-9)


DIM = 8
MATMUL = 2 * DIM ** 3  # one [DIM, DIM] @ [DIM, DIM]


def _while_matmuls(x, n):
    """x @ x applied n times (n traced: a data-dependent while loop)."""
    def body(c):
        i, y = c
        return i + 1, y @ x
    return jax.lax.while_loop(lambda c: c[0] < n, body, (0, x))[1]


def test_while_loops_counted_at_assumed_or_measured_trips():
    """A while loop of n = 5 data-dependent trips: counted at `while_trips` per run statically,
    at 5 when measured; the measured run returns the function's own result."""
    x = jnp.eye(DIM) * 0.5
    n = jnp.asarray(5)
    closed = jax.make_jaxpr(_while_matmuls)(x, n)
    for trips in (1.0, 3.0):
        got = roofline.count_jaxpr(closed, while_trips=trips)
        assert got.flops.matmul == trips * MATMUL
        assert got.assumed and got.loops[0].how == roofline.ASSUMED
    counts, out = roofline.measure_trips(_while_matmuls, x, n)
    got = roofline.count_jaxpr(closed, measured=counts)
    assert got.flops.matmul == 5 * MATMUL
    assert not got.assumed
    assert jnp.allclose(out, _while_matmuls(x, n))


def test_measured_trips_inside_scans_conds_and_vmap():
    """Nested control flow, trips known by construction: a scan of 4 steps whose step i runs a
    while of i trips (0+1+2+3 = 6 matmuls) and, on odd steps only, a cond branch with one matmul
    (2 matmuls; the static count takes that branch on all 4 steps); under vmap over members
    with 2 and 5 trips, the batched loop runs 5 trips (while any member's predicate holds)."""
    x = jnp.eye(DIM) * 0.5

    def f(x):
        def step(y, i):
            y = _while_matmuls(y, i)
            y = jax.lax.cond(i % 2 == 1, lambda z: z @ x, lambda z: z * 1.0, y)
            return y, None
        return jax.lax.scan(step, x, jnp.arange(4))[0]

    closed = jax.make_jaxpr(f)(x)
    static = roofline.count_jaxpr(closed)
    assert static.flops.matmul == 4 * MATMUL + 4 * MATMUL  # 1 assumed trip + max branch, × 4
    counts, out = roofline.measure_trips(f, x)
    assert roofline.count_jaxpr(closed, measured=counts).flops.matmul == (6 + 2) * MATMUL
    assert jnp.allclose(out, f(x))

    g = jax.vmap(_while_matmuls, in_axes=(None, 0))
    ns = jnp.asarray([2, 5])
    counts, out = roofline.measure_trips(g, x, ns)
    got = roofline.count_jaxpr(jax.make_jaxpr(g)(x, ns), measured=counts)
    assert got.flops.matmul == 5 * 2 * MATMUL  # 5 trips, each a matmul per member
    assert jnp.allclose(out, g(x, ns))


def test_times_csv_gives_achieved_rates(tmp_path):
    """With bench_trainer's CSV the rate of a piece is its FLOPs over its call time and the
    fraction is that over the peak; a piece missing from the CSV gets no rate."""
    sets = ["--set", "sac_hidden=(16,16)", "--set", "cnml_hidden=(16,16)"]
    cfg = resolve(cpu_smoke(TrainConfig(env="PointUMaze", preset="official",
                                        sac_hidden=(16, 16), cnml_hidden=(16, 16))))
    n_sac = sac_updates_per_round(cfg)
    weights = bench_trainer.calls_per_round(cfg)  # the pieces a round calls
    names = [n for n, k in bench_trainer.row_names(n_sac, cfg.f_steps).items() if weights[k]]
    path = tmp_path / "bench_trainer.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["piece", "seeds", "first_s", "call_ms", "per_round",
                                          "round_ms", "device", "env", "utd"])
        w.writeheader()
        for i, name in enumerate(names[1:]):  # every piece but the first
            w.writerow({"piece": name, "seeds": 1, "first_s": 1.0, "call_ms": 2.0 + i,
                        "per_round": 1.0, "round_ms": 2.0 + i, "device": "cpu:cpu",
                        "env": "PointUMaze", "utd": cfg.utd})
    timed = roofline.main(["--quick", "--seeds", "1", *sets, "--times", str(path),
                           "--peak-tflops", "2"])
    assert [r["piece"] for r in timed] == names
    assert "tflops" not in timed[0]
    for i, r in enumerate(timed[1:]):
        assert r["gflop_call"] > 0
        assert r["tflops"] == pytest.approx(r["gflop_call"] * 1e9 / ((2.0 + i) * 1e-3) / 1e12)
        assert r["peak_frac"] == pytest.approx(r["tflops"] / 2.0)
