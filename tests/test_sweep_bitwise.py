"""Bit-for-bit sweeps on CPU (issue #8): with `members="map"` and no fused multiply-adds, a
member is its seed run alone in every bit, and, with XLA's common-subexpression elimination off
as well, sharding the members over 4 devices changes no bit. XLA flags are read once per
process, so each part runs in a child process with its flags (`FLAGS`) and 4 host devices;
`XLA_FLAGS="…" python tests/test_sweep_bitwise.py [member|sharded]` runs one part directly."""

import os
import subprocess
import sys

import pytest

# No FMA (its contraction depends on the surrounding fusion) for both parts. Sharded: CSE off
# too. Compiled for several devices, the program goes through the SPMD passes first, and CSE
# then merges other expressions than in the one-device program (measured on a PointUMaze
# rollout: 38 fewer adds, 24 fewer multiplies and 34 fewer slices per device), after which
# the physics rounds differently in the last bits (velocities ≈ 30 ulp apart after 22 steps,
# one env's first success 11 steps earlier); with CSE off on both sides they are equal. Which
# merged expression changes the rounding has not been isolated.
_NO_FMA = "--xla_cpu_max_isa=AVX --xla_force_host_platform_device_count=4"
FLAGS = {"member": _NO_FMA, "sharded": _NO_FMA + " --xla_disable_hlo_passes=cse"}
ROUNDS = 3  # round 0: collect, f_φ, eval; 1: + propose, SAC, meta-NML; 2: + SAC, eval


def differing(a, b, index=None) -> list[str]:
    """Paths of the leaves of pytree `a` (its member `index`, if given) that differ from `b`."""
    import jax
    import numpy as np

    out = []
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b),
                            strict=True):
        x = np.asarray(x) if index is None else np.asarray(x)[index]
        if not np.array_equal(x, np.asarray(y)):
            out.append(jax.tree_util.keystr(path))
    return out


def check(part: str) -> None:
    """part "member": member i of the mapped sweep = its seed alone; "sharded": the sweep with
    its members sharded over 4 devices = the same sweep on one."""
    if part not in ("member", "sharded"):
        raise ValueError(f"part {part!r}: expected 'member' or 'sharded'")
    import jax

    jax.config.update("jax_numpy_rank_promotion", "raise")
    from outpace_jax import sweep as sw
    from outpace_jax.trainer import Program, Runner, schedule
    from tests.test_trainer import TINY

    assert jax.device_count() == 4, jax.devices()
    program = Program(TINY)
    mems = sw.members(2, [{"sac_lr": 1e-4}, {"sac_lr": 3e-4}], n_devices=4)
    keys, hp = sw.member_inputs(program.default_hparams(), mems)
    sharding = sw.member_sharding(len(mems))
    mapped = Runner(program, batched=True, members="map")
    i = 3
    a = mapped.init(keys, hp)
    if part == "member":  # member i against its seed alone
        other, index = Runner(program), i
        o = other.init(keys[i], jax.tree.map(lambda x: x[i], hp))
    else:  # the whole sweep against itself sharded
        other, index = Runner(program, batched=True, members="map", sharding=sharding), None
        o = other.init(*jax.device_put((keys, hp), sharding))
    for r in range(ROUNDS):
        a, ma = mapped.train_round(a, schedule(TINY, r))
        o, mo = other.train_round(o, schedule(TINY, r))
        if part == "sharded":
            for leaf in jax.tree.leaves(o):
                assert leaf.sharding.is_equivalent_to(sharding, leaf.ndim), leaf.sharding
        assert not (bad := differing(a, o, index)), f"round {r}, {part}: state differs in {bad}"
        assert not (bad := differing(ma, mo, index)), f"round {r}, {part}: metrics differ in {bad}"
    print(f"bit for bit over {ROUNDS} rounds: " + (f"member {i} = alone" if part == "member"
                                                     else "sharded = unsharded"))


def _child(part: str) -> None:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "XLA_FLAGS": FLAGS[part], "PYTHONPATH": root}
    env.pop("JAX_DISABLE_MOST_OPTIMIZATIONS", None)  # the compiler settings users get (conftest)
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), part], env=env, cwd=root,
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "bit for bit" in proc.stdout


@pytest.mark.slow
def test_member_bit_for_bit():
    _child("member")


@pytest.mark.slow
def test_sharding_bit_for_bit():
    _child("sharded")


def test_member_loop_checked():
    from outpace_jax.trainer import over_members

    with pytest.raises(ValueError, match="'scan'"):
        over_members(lambda x: x, how="scan")


if __name__ == "__main__":
    import jax

    jax.config.update("jax_compilation_cache_dir", os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "build", "jax_cache"))
    check(sys.argv[1] if len(sys.argv) > 1 else "member")
