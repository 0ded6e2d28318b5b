"""SAC's updates inside the collect (`interleave_updates`), against the pieces they replace: the
same updates as `sac_updates` called between the collect's env steps, the acting policy the one
of that moment, the evaluation the round's starting policy's (CPU)."""

import dataclasses
import functools

import jax
import numpy as np
import pytest

from outpace_jax.trainer import Program, Runner, interleave_chunk, schedule
from tests.test_trainer import TINY

# 0.5 updates per env step of each of 4 envs: 2 after every env step, 200 per round of 100 steps
ILV = dataclasses.replace(TINY, utd=0.5, interleave_updates=True)


def test_interleave_chunk_closed_forms():
    # (updates per round, T, actor period) → (env steps per chunk, updates per chunk)
    assert interleave_chunk(200, 100, 2) == (1, 2)  # 2 per step: one period
    assert interleave_chunk(100, 100, 2) == (2, 2)  # 1 per step (E = 1, utd 1): every 2nd step
    assert interleave_chunk(300, 100, 2) == (2, 6)  # 3 per step
    assert interleave_chunk(6000, 300, 2) == (1, 20)  # the Ant: 20 envs, utd 1
    assert interleave_chunk(300, 100, 3) == (1, 3)
    with pytest.raises(ValueError, match="150 SAC updates per round are not a whole number"):
        interleave_chunk(150, 100, 2)
    with pytest.raises(ValueError, match="99-step episodes do not split into chunks of 2"):
        interleave_chunk(99, 99, 2)


def test_interleave_with_a_fractional_share_per_env_step_is_refused():
    with pytest.raises(ValueError, match="16 SAC updates per round are not a whole number"):
        Program(dataclasses.replace(TINY, interleave_updates=True))  # utd 0.04 × 4 envs


def test_schedule_moves_the_updates_into_the_collect():
    plain = dataclasses.replace(ILV, interleave_updates=False)
    for r in range(3):
        a, b = schedule(ILV, r), schedule(plain, r)
        assert a.sac_updates == b.sac_updates == (0 if r == 0 else 200)
        assert a.sac_in_collect and not b.sac_in_collect


@pytest.fixture(scope="module")
def start():
    """ILV's program and a state after its random round 0 and one round with updates."""
    runner = Runner(Program(ILV))
    state = runner.init(jax.random.PRNGKey(3), runner.program.default_hparams())
    for r in (0, 1):
        state, _ = runner.train_round(state, schedule(ILV, r))
    return runner.program, jax.device_get(state)


def _collect(prog, state, evaluate=False, updates=0):
    fn = jax.jit(functools.partial(prog.collect, random_actions=False, evaluate=evaluate,
                                   updates=updates))
    return jax.device_get(fn(jax.device_put(state)))


def test_the_updates_are_those_of_sac_updates_between_the_env_steps(start):
    """The SAC state after the interleaved collect equals 100 calls of the SAC piece
    (`sac_updates(·, 2)`, jitted on its own) from the documented key, none of which sees the
    env: the updates depend on the buffers of the round's start only."""
    prog, state = start
    inter, m = _collect(prog, state, updates=200)
    one = jax.jit(functools.partial(prog.sac_updates, n=2))
    ref = jax.device_put(state.replace(rng=jax.random.fold_in(state.rng, 1)))
    for _ in range(100):
        ref, _ = one(ref)
    ref = jax.device_get(ref)
    assert int(inter.sac.step) - int(state.sac.step) == 200
    for a, b in zip(jax.tree.leaves(inter.sac), jax.tree.leaves(ref.sac), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert {"sac/critic_loss", "sac/q_mean", "sac/q_band_high"} <= set(m)
    # the buffers and the pool got this round's episodes as without the updates
    plain, _ = _collect(prog, state)
    assert int(inter.main.size) == int(plain.main.size) > int(state.main.size)
    assert int(inter.env_steps) == int(plain.env_steps) == int(state.env_steps) + 400


def test_the_acting_policy_is_the_one_of_that_env_step(start):
    """Each env's first action is the round's starting policy's (as without the updates: the
    same keys and parameters); from the first update on they differ."""
    prog, state = start
    inter, _ = _collect(prog, state, updates=200)
    plain, _ = _collect(prog, state)
    p = int(state.main.ptr)
    first = np.asarray(inter.main.action[p]), np.asarray(plain.main.action[p])
    np.testing.assert_array_equal(*first)  # episode 0, t = 0
    later = slice(p + 1, p + 10)  # episode 0, t = 1 … 9 (the buffer's capacity holds them)
    assert int(plain.main.size) >= p + 10
    assert not np.allclose(inter.main.action[later], plain.main.action[later])


def test_the_evaluation_inside_keeps_the_round_s_starting_policy(start):
    """With the evaluation in the same collect, its metrics equal `evaluate` of the state the
    collect started from (float32 rounding of a larger batch), not of the updated policy."""
    prog, state = start
    _, m = _collect(prog, state, evaluate=True, updates=200)
    ev = jax.device_get(jax.jit(prog.evaluate)(jax.device_put(state)))
    for k in ev:
        np.testing.assert_allclose(m[k], ev[k], rtol=1e-5, atol=1e-5, err_msg=k)
