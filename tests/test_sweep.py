"""Sweeps: grid parsing, member padding, memory guard, and the sharded program equal to the
unsharded one and to every member run alone (bit for bit on CPU)."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from outpace_jax import sweep as sw
from outpace_jax.trainer import Program, Runner, schedule
from tests.test_trainer import TINY


def test_parse_and_split_grid():
    programs, settings = sw.split_grid(sw.parse_grid(["lr=1e-4,3e-4", "L=0.02", "num_envs=4,8"]))
    assert programs == [{"num_envs": 4}, {"num_envs": 8}]
    assert settings == [{"sac_lr": 1e-4, "L": 0.02}, {"sac_lr": 3e-4, "L": 0.02}]
    with pytest.raises(ValueError, match="bogus"):
        sw.split_grid(sw.parse_grid(["bogus=1"]))
    with pytest.raises(ValueError, match="name=v1,v2"):
        sw.parse_grid(["lr"])


def test_members_padded_to_devices():
    mems = sw.members(3, [{"L": 0.1}], n_devices=4)
    assert len(mems) == 4 and [m.padding for m in mems] == [False] * 3 + [True]
    assert [m.seed for m in mems[:3]] == [0, 1, 2]
    with pytest.raises(ValueError, match="divide"):
        sw.member_sharding(3)


def test_memory_guard_message():
    with pytest.raises(MemoryError, match="GiB"):
        sw.check_memory(per_member=2**50, n_members=4)


MEMBERS = sw.members(2, [{"sac_lr": 1e-4}, {"sac_lr": 3e-4}], n_devices=4)
ROUNDS = [0, 1]


def sweep_metrics(sharded: bool):
    program = Program(TINY)
    runner = Runner(program, batched=True)
    hp = sw.stack_hparams(program.default_hparams(), MEMBERS)
    keys = jnp.stack([jax.random.PRNGKey(m.seed) for m in MEMBERS])
    if sharded:
        keys, hp = jax.device_put((keys, hp), sw.member_sharding(len(MEMBERS)))
    state = runner.init(keys, hp)
    out = []
    for r in ROUNDS:
        state, m = runner.train_round(state, schedule(TINY, r))
        out.append({k: np.asarray(v) for k, v in m.items()})
    return out, state


@pytest.mark.skipif(jax.device_count() < 4, reason="needs 4 (host) devices")
def test_sharded_equals_unsharded_and_alone():
    sharded, st = sweep_metrics(True)
    assert len(st.env_steps.sharding.device_set) == 4
    plain, _ = sweep_metrics(False)
    for a, b in zip(sharded, plain, strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # member 3 (seed 1, lr 3e-4) run alone through the unbatched runner
    program = Program(TINY)
    runner = Runner(program)
    m = MEMBERS[3]
    hp = program.default_hparams().replace(sac_lr=jnp.float32(dict(m.overrides)["sac_lr"]))
    state = runner.init(jax.random.PRNGKey(m.seed), hp)
    for r, ref in zip(ROUNDS, plain, strict=True):
        state, got = runner.train_round(state, schedule(TINY, r))
        for k in got:
            np.testing.assert_array_equal(np.asarray(got[k]), ref[k][3], err_msg=k)
