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

import jax
import jax.numpy as jnp
import numpy as np

from outpace_jax import checkpoint, curriculum, potential
from outpace_jax import sweep as sw
from outpace_jax.trainer import Program, Runner, TrainState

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
    runner = Runner(program, batched=True, sharding=sw.member_sharding(len(mems)))
    keys = jnp.stack([jax.random.PRNGKey(m.seed) for m in mems])
    state = runner.init(keys, sw.stack_hparams(program.default_hparams(), mems))
    state, _ = checkpoint.restore(run_dir, state)
    return program, jax.tree.map(lambda x: x[member], state)


def proposals(program: Program, st: TrainState, key: jax.Array) -> dict[str, np.ndarray]:
    """Outpace.propose's goals [K, G] from st, without and with the cap, on one p_CNML draw."""
    cfg = program.config
    states = curriculum.candidate_states(st.pool, program.candidate_stride)
    P, S, G = states.shape
    flat = states.reshape(P * S, G)
    k1, k2 = jax.random.split(key)
    gp = st.outcomes[jax.random.choice(k1, st.outcomes.shape[0], (cfg.num_goals,),
                                       replace=False)]
    p_all = program.p_cnml(st, jnp.concatenate([flat, gp], axis=0), k2)
    start = jnp.broadcast_to(st.pool.ag[:, :1], (P, S, G)).reshape(P * S, G)
    w = st.pool.valid.astype(jnp.float32)[:, None]
    s0 = jnp.sum(st.pool.ag[:, 0] * w, axis=0) / jnp.maximum(jnp.sum(w), 1.0)

    def v_of(a: jax.Array, s: jax.Array) -> jax.Array:
        s = program.scale_goal(s)
        v = -potential.value(st.potential, program.scale_goal(a), s)
        return v if cfg.cost_form == "official" else v + potential.value(st.potential, s, s)

    out = {}
    for name, vg in (("no cap", None), ("cap", v_of(jnp.broadcast_to(s0, gp.shape), gp))):
        cost = curriculum.goal_costs(
            p_all[: P * S], v_of(start, flat), p_all[P * S:], st.hp.L, cost=cfg.cost,
            form=cfg.cost_form, f_scale=program.c.max_dis * (1.0 - st.hp.gamma),
            c=st.hp.guidance_c, v_goals=vg)
        goals, _ = curriculum.propose_goals(cost.reshape(cfg.num_goals, P, S), states,
                                            st.pool.valid, cfg.matcher)
        out[name] = np.asarray(goals)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--member", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0, help="key of the p_CNML draws")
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
    for name, goals in proposals(program, st, jax.random.fold_in(key, 1)).items():
        print(f"re-proposed, {name}: distance mean {dist(goals).mean():.2f}, "
              f"min {dist(goals).min():.2f}, max {dist(goals).max():.2f}")


if __name__ == "__main__":
    main()
