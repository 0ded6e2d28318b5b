"""Sweeps: grid parsing, member padding, memory guard, the sharded program equal to the
unsharded one to float32 rounding (not bit for bit under vmap: see the sharded test), and a
member equal to its seed run alone. Bit for bit (members="map", no FMA):
tests/test_sweep_bitwise.py."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec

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


def test_one_device_sweep_state_keeps_its_sharding():
    """On a one-device mesh (a sweep on one GPU) XLA labels a piece's outputs replicated unless
    the piece says otherwise: the same bytes under another sharding, but a piece first called
    after round 0 then lowers to another program text than one compiled up front from the
    initial state, which the persistent compilation cache files under another key. Every leaf
    keeps the init's sharding exactly (`is_equivalent_to` would accept the replicated label)."""
    program = Program(TINY)
    mems = sw.members(2, [{}], n_devices=1)
    one = Mesh(np.asarray(jax.devices()[:1]), ("sweep",))
    sharding = NamedSharding(one, PartitionSpec("sweep"))
    runner = Runner(program, batched=True, sharding=sharding)
    inputs = sw.member_inputs(program.default_hparams(), mems)
    state = runner.init(*jax.device_put(inputs, sharding))
    state, _ = runner.train_round(state, schedule(TINY, 0))
    moved = [jax.tree_util.keystr(path) for path, leaf in jax.tree_util.tree_leaves_with_path(state)
             if leaf.sharding != sharding]
    assert not moved, f"{len(moved)} leaves relabelled, e.g. {moved[:3]}"


# slow: the layout is checked in the default suite (test_sweep_distributed.py
# test_put_local_gather_one_process), the numbers bit for bit in test_sweep_bitwise.py (slow).
@pytest.mark.slow
@pytest.mark.skipif(jax.device_count() < 4, reason="needs 4 (host) devices")
def test_sharded_sweep_matches_unsharded():
    """The member axis really is split over 4 devices (every leaf of the state), and sharding
    changes no number beyond float32 rounding. It is not bit for bit: XLA fuses reductions
    differently per shard (measured: last-bit differences in the Gram–Schmidt orthogonal init,
    SAC's Q mean, meta-NML's loss and the MJX step), and a 100-step rollout's wall contacts
    amplify such a bit into a different episode, so the learners are compared on one shared
    state and the physics per step."""
    program = Program(TINY)
    mems = sw.members(2, [{"sac_lr": 1e-4}, {"sac_lr": 3e-4}], n_devices=4)
    keys, hp = sw.member_inputs(program.default_hparams(), mems)
    sharding = sw.member_sharding(len(mems))
    runner = Runner(program, batched=True, sharding=sharding)
    state = runner.init(*jax.device_put((keys, hp), sharding))
    # every leaf split over the members, buffers included (not replicated on each device)
    for leaf in jax.tree.leaves(state):
        assert leaf.sharding.is_equivalent_to(sharding, leaf.ndim), leaf.sharding
    plain = Runner(program, batched=True).init(keys, hp)
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(plain), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    state, m = runner.train_round(state, schedule(TINY, 0))  # collect + f_φ + eval, sharded
    assert all(np.all(np.isfinite(np.asarray(v))) for v in m.values())
    host = jax.device_get(state)
    a, b = jax.device_put(host), jax.device_put(host, sharding)
    fns = runner.pieces(sac_updates=4, f_steps=2)
    for fn in (fns["sac"], fns["f_phi"]):
        (a, ma), (b, mb) = fn(a), fn(b)
        for k in ma:
            np.testing.assert_allclose(np.asarray(ma[k]), np.asarray(mb[k]), rtol=1e-5,
                                       atol=1e-7, err_msg=k)
    (_, ma), (_, mb) = fns["cnml_epoch"](a), fns["cnml_epoch"](b)
    for k in ma:
        np.testing.assert_allclose(np.asarray(ma[k]), np.asarray(mb[k]), rtol=1e-5, err_msg=k)
    env = program.env
    es = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    act = jnp.tile(jnp.array([[1.0, 0.1]]), (4, 1))
    step = jax.jit(jax.vmap(env.step))
    one = step(es, act).obs
    two = step(jax.device_put(es, sharding), jax.device_put(act, sharding)).obs
    np.testing.assert_allclose(np.asarray(one), np.asarray(two), atol=1e-5)


@pytest.mark.slow
def test_member_equals_same_seed_alone():
    """A member is the same run as its seed and setting alone: bit for bit at init; after a
    round (collect, f_φ, eval) to float32 rounding only: XLA orders the batched f_φ
    bias-gradient sum differently (measured 1.3e-5 on one leaf), and Adam's first steps
    (≈ lr · sign(g)) can turn that into up to lr = 3e-4 on a parameter whose gradient is ≈ 0."""
    program = Program(TINY)
    mems = sw.members(2, [{"sac_lr": 1e-4}, {"sac_lr": 3e-4}], n_devices=1)
    keys, hp = sw.member_inputs(program.default_hparams(), mems)
    batched, alone = Runner(program, batched=True), Runner(program)
    i = 3
    state = batched.init(keys, hp)
    solo = alone.init(keys[i], jax.tree.map(lambda x: x[i], hp))
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(solo), strict=True):
        np.testing.assert_array_equal(np.asarray(x)[i], np.asarray(y))
    state, m = batched.train_round(state, schedule(TINY, 0))
    solo, m_solo = alone.train_round(solo, schedule(TINY, 0))
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(solo), strict=True):
        np.testing.assert_allclose(np.asarray(x)[i], np.asarray(y), rtol=1e-4, atol=1e-3)
    for k in m_solo:
        np.testing.assert_allclose(np.asarray(m[k])[i], np.asarray(m_solo[k]), rtol=1e-4,
                                   atol=1e-5, err_msg=k)


def test_aggregate_writes_summaries_and_draws_curves_only_with_matplotlib(tmp_path, monkeypatch,
                                                                          capsys):
    import json
    import sys

    from experiments import sweep as sweep_cli

    rows = []
    for i, succ in enumerate(([0.0, 0.5, 1.0], [0.0, 0.0, 0.9])):
        d = tmp_path / f"00{i}_default_s{i}"
        d.mkdir()
        with open(d / "metrics.jsonl", "w") as f:
            for k, p in enumerate(succ):
                f.write(json.dumps({"env_steps": 1000 * k, "eval/success_rate": p}) + "\n")
        rows.append({"member": d.name, "setting": "default", "seed": i, "final_success": succ[-1],
                     "steps_to_0.9": 2000, "wall_s": 1.0, "failed": False, "dir": str(d)})
    with_plots, without = tmp_path / "with", tmp_path / "without"
    with_plots.mkdir()
    without.mkdir()
    sweep_cli.aggregate(str(with_plots), rows)
    assert (with_plots / "curves.png").stat().st_size > 0
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` now raises
    sweep_cli.aggregate(str(without), rows)
    assert not (without / "curves.png").exists()
    assert "matplotlib is not installed" in capsys.readouterr().out
    lines = (without / "summary.csv").read_text().splitlines()
    assert lines[0] == "member,setting,seed,final_success,steps_to_0.9,wall_s,failed"
    assert lines[1:] == ["000_default_s0,default,0,1.0,2000,1.0,False",
                         "001_default_s1,default,1,0.9,2000,1.0,False"]
    assert (without / "summary.md").read_text() == (with_plots / "summary.md").read_text()
