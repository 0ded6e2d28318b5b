"""Where OUTPACE's curriculum stands near the final goal, from a sweep's last checkpoint:
    python -m experiments.probe_curriculum SWEEP_DIR [--member 0] [--seed 0]

Prints, for one member of a one-setting sweep: how close the pool's candidate states come to
the final goal and p_CNML(e=1|s) on them by distance band; the proposed goals' distances; and
the proposal recomputed from the same state (same p_CNML draw) without and with
`cost_v_cap`, so that a curriculum that stalls next to the final goal can be told apart:
no candidate there (the pool has not got there), or candidates there that the cost ranks below
others (p_CNML saturated, the temporal-distance term deciding).
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from experiments.sweep import init_members
from outpace_jax import checkpoint, curriculum
from outpace_jax import sweep as sw
from outpace_jax.trainer import Program, TrainState

BANDS = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0, np.inf)


def restore_member(run_dir: str, member: int) -> tuple[Program, TrainState]:
    """The member's TrainState from the sweep's latest checkpoint (seeds of one setting)."""
    meta = checkpoint.latest_meta(run_dir)
    if meta is None:
        raise SystemExit(f"no checkpoint under {run_dir!r}")
    program = Program(checkpoint.config_from_dict(meta["config"]))
    mems = sw.members(meta["members"], [{}], 1, first_seed=program.config.seed,
                      pad_to=meta["members"])
    if not 0 <= member < len(mems):
        raise SystemExit(f"--member {member}: the sweep has members 0..{len(mems) - 1}")
    _, state = init_members(program, mems, sw.member_sharding(len(mems)))
    state, _ = checkpoint.restore(run_dir, state)
    return program, jax.tree.map(lambda x: x[member], state)


def proposals(program: Program, st: TrainState) -> dict[str, np.ndarray]:
    """The goals [K, G] the curriculum proposes from st, without and with the cap (the same
    state, hence the same p_CNML draw)."""
    out = {}
    for name, cap in (("no cap", False), ("cap", True)):
        prog = Program(dataclasses.replace(program.config, cost_v_cap=cap))
        out[name] = np.asarray(prog.propose(st)[0].goals)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--member", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0, help="key of the p_CNML draw on the pool")
    args = ap.parse_args()
    program, st = restore_member(args.run_dir, args.member)
    final = np.asarray(program.env.final_goal)
    dist = lambda x: np.linalg.norm(np.asarray(x) - final, axis=-1)  # noqa: E731
    cand = np.asarray(curriculum.candidate_states(st.pool, program.candidate_stride))
    cand = cand[np.asarray(st.pool.valid)].reshape(-1, cand.shape[-1])
    if len(cand) == 0:
        raise SystemExit("the pool holds no trajectory that moved")
    key = jax.random.PRNGKey(args.seed)
    p = np.asarray(program.p_cnml(st, jnp.asarray(cand), key))
    d = dist(cand)
    print(f"{program.config.env}, {len(cand)} candidate states; nearest to the final goal "
          f"{d.min():.2f}")
    print("| distance to final goal | candidates | mean p | max p |\n|---|---|---|---|")
    for lo, hi in zip(BANDS[:-1], BANDS[1:], strict=True):
        m = (d >= lo) & (d < hi)
        if m.any():
            print(f"| [{lo}, {hi}) | {m.sum()} | {p[m].mean():.3f} | {p[m].max():.3f} |")
    print(f"proposed goals (state): distance mean {dist(st.goals).mean():.2f}, "
          f"min {dist(st.goals).min():.2f}")
    for name, goals in proposals(program, st).items():
        print(f"re-proposed, {name}: distance mean {dist(goals).mean():.2f}, "
              f"min {dist(goals).min():.2f}, max {dist(goals).max():.2f}")


if __name__ == "__main__":
    main()
