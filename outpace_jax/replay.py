"""Trajectory-shaped ring replay buffers on device, with 'future' HER relabelling (SPEC §2).

    buf = replay.init(capacity_episodes=30_000, horizon=100, obs_size=6, goal_size=2,
                      action_size=2)
    buf = replay.add_episodes(buf, obs, ag, goal, action, start, end)   # E episodes at once
    s = replay.sample(buf, rng, 512, future_p=0.8, success_radius=0.5)
    s = replay.sample_mixed(main, post, rng, 512, frac_b=0.2, success_radius=0.5)

A buffer stores whole episodes — raw obs [C, T+1, O], achieved goal [C, T+1, G], goal [C, T, G],
action [C, T, A] — plus a per-episode valid range [start, end): transition t (obs[t], action[t],
obs[t+1]) is in this buffer iff start <= t < end. OUTPACE's three buffers each keep their part
of an episode: the main buffer the part before the agent first reaches its curriculum goal, the
post-success buffer the rest, B_f the curriculum-phase part; a whole episode is (0, T).

Sampling is uniform over valid transitions (episode ∝ its valid count, t uniform in its range;
drawn as one flat index, so exactly uniform). With probability future_p the goal is replaced by
ag[t′] with t′ uniform in {t+1, …, end} of the same episode (reference HER 'future', 0.8), and
success = done = ‖next_ag − goal‖ ≤ success_radius is recomputed for every row.

Empty buffers: `sample` never NaNs; it returns rows gathered from slot 0 (zeros before anything
was added) with `valid = False`. `sample_mixed` falls back to buffer a when b is empty; the caller
must not train on rows with `valid = False` (only possible while buffer a itself is empty).

Memory (float32, int32 ranges): bytes = C·[4((T+1)(O+G) + T(G+A)) + 8]. The reference's 3M
transition main buffer for a point maze (T = 100, O = 6, G = 2, A = 2: C = 30,000 episodes) is
145,200,008 bytes ≈ 145 MB (≈ 138 MiB); `nbytes` computes it for any env (Ant, T = 300,
O = 29, A = 8: C = 10,000 → 0.49 GB). `add_episodes` writes with scatter: donate the buffer
(`jax.jit(..., donate_argnums=0)`) so XLA updates it in place instead of copying it.
"""

from __future__ import annotations

import flax.struct as struct
import jax
import jax.numpy as jnp

__all__ = [
    "ReplayBuffer",
    "Sample",
    "init",
    "add_episodes",
    "sample",
    "sample_mixed",
    "nbytes",
    "num_transitions",
    "first_success",
    "sample_achieved",
]


@struct.dataclass
class ReplayBuffer:
    """Ring buffer of C episodes of horizon T. ptr: next slot to write; size: filled slots."""

    obs: jax.Array  # [C, T+1, O]
    ag: jax.Array  # [C, T+1, G]
    goal: jax.Array  # [C, T, G]
    action: jax.Array  # [C, T, A]
    start: jax.Array  # [C] int32
    end: jax.Array  # [C] int32
    ptr: jax.Array  # [] int32
    size: jax.Array  # [] int32

    @property
    def capacity(self) -> int:
        return self.obs.shape[0]

    @property
    def horizon(self) -> int:
        return self.goal.shape[1]


@struct.dataclass
class Sample:
    """A relabelled batch of B transitions from one buffer (or two, `sample_mixed`).

    obs, next_obs: [B, O] raw observations; ag, next_ag: [B, G]; goal: [B, G] (relabelled);
    action: [B, A]; success, done: [B] float32 (1.0 iff ‖next_ag − goal‖ <= radius);
    relabelled: [B] bool; episode, t: [B] int32 slot and time of the transition;
    goal_t: [B] int32, t′ of a relabelled goal (else t); valid: [B] bool (False only when the
    source buffer was empty; such rows are zeros from slot 0).
    """

    obs: jax.Array
    next_obs: jax.Array
    ag: jax.Array
    next_ag: jax.Array
    goal: jax.Array
    action: jax.Array
    success: jax.Array
    done: jax.Array
    relabelled: jax.Array
    episode: jax.Array
    t: jax.Array
    goal_t: jax.Array
    valid: jax.Array


def nbytes(capacity_episodes: int, horizon: int, obs_size: int, goal_size: int,
           action_size: int) -> int:
    """Device bytes of a buffer `init` would allocate (float32 data, int32 ranges/counters)."""
    c, t = capacity_episodes, horizon
    per_ep = 4 * ((t + 1) * (obs_size + goal_size) + t * (goal_size + action_size)) + 8
    return c * per_ep + 8


def init(capacity_episodes: int, horizon: int, obs_size: int, goal_size: int,
         action_size: int) -> ReplayBuffer:
    """Empty buffer of `capacity_episodes` slots (all ranges empty)."""
    for name, v in [("capacity_episodes", capacity_episodes), ("horizon", horizon),
                    ("obs_size", obs_size), ("goal_size", goal_size),
                    ("action_size", action_size)]:
        if int(v) < 1:
            raise ValueError(f"{name}={v} must be >= 1")
    c, t = capacity_episodes, horizon
    f32 = jnp.float32
    return ReplayBuffer(
        obs=jnp.zeros((c, t + 1, obs_size), f32),
        ag=jnp.zeros((c, t + 1, goal_size), f32),
        goal=jnp.zeros((c, t, goal_size), f32),
        action=jnp.zeros((c, t, action_size), f32),
        start=jnp.zeros((c,), jnp.int32),
        end=jnp.zeros((c,), jnp.int32),
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def add_episodes(buf: ReplayBuffer, obs: jax.Array, ag: jax.Array, goal: jax.Array,
                 action: jax.Array, start: jax.Array, end: jax.Array) -> ReplayBuffer:
    """Write E episodes into the next E slots (ring: overwrites the oldest).

    obs [E, T+1, O], ag [E, T+1, G], goal [E, T, G], action [E, T, A], start/end [E] int
    (valid transitions t ∈ [start, end); clipped to 0 <= start <= end <= T; start == end is an
    empty range that is never sampled). Requires E <= capacity.
    """
    e = obs.shape[0]
    c, t = buf.capacity, buf.horizon
    want = {
        "obs": (e, t + 1, buf.obs.shape[-1]),
        "ag": (e, t + 1, buf.ag.shape[-1]),
        "goal": (e, t, buf.goal.shape[-1]),
        "action": (e, t, buf.action.shape[-1]),
        "start": (e,),
        "end": (e,),
    }
    got = {"obs": obs, "ag": ag, "goal": goal, "action": action, "start": start, "end": end}
    for name, shape in want.items():
        if tuple(got[name].shape) != shape:
            raise ValueError(f"add_episodes: {name} shape {tuple(got[name].shape)}, "
                             f"expected {shape}")
    if e > c:
        raise ValueError(f"add_episodes: E={e} episodes exceed capacity {c}")
    idx = (buf.ptr + jnp.arange(e, dtype=jnp.int32)) % c
    start = jnp.clip(jnp.asarray(start, jnp.int32), 0, t)
    end = jnp.clip(jnp.asarray(end, jnp.int32), start, t)
    return buf.replace(
        obs=buf.obs.at[idx].set(obs.astype(buf.obs.dtype)),
        ag=buf.ag.at[idx].set(ag.astype(buf.ag.dtype)),
        goal=buf.goal.at[idx].set(goal.astype(buf.goal.dtype)),
        action=buf.action.at[idx].set(action.astype(buf.action.dtype)),
        start=buf.start.at[idx].set(start),
        end=buf.end.at[idx].set(end),
        ptr=((buf.ptr + e) % c).astype(jnp.int32),
        size=jnp.minimum(buf.size + e, c).astype(jnp.int32),
    )


def num_transitions(buf: ReplayBuffer) -> jax.Array:
    """Valid transitions stored: [] int32."""
    return jnp.sum(jnp.maximum(buf.end - buf.start, 0))


def _draw(buf: ReplayBuffer, rng: jax.Array, n: int):
    """(episode [n], t [n], total []): uniform over valid transitions (0s when empty)."""
    counts = jnp.maximum(buf.end - buf.start, 0)
    cum = jnp.cumsum(counts)
    total = cum[-1]
    u = jax.random.randint(rng, (n,), 0, jnp.maximum(total, 1), dtype=jnp.int32)
    ep = jnp.minimum(jnp.searchsorted(cum, u, side="right"), buf.capacity - 1).astype(jnp.int32)
    t = buf.start[ep] + (u - (cum[ep] - counts[ep]))
    return ep, jnp.clip(t, 0, buf.horizon - 1), total


def sample_achieved(buf: ReplayBuffer, rng: jax.Array, n: int) -> jax.Array:
    """n achieved goals ag[t] of valid transitions, uniform over them: [n, G] (zeros if empty)."""
    ep, t, _ = _draw(buf, rng, n)
    return buf.ag[ep, t]


def sample(buf: ReplayBuffer, rng: jax.Array, batch_size: int, future_p: float = 0.8, *,
           success_radius: float) -> Sample:
    """B transitions uniform over the valid ones, HER-relabelled ('future', prob future_p).

    batch_size: static B; future_p, success_radius: floats or traced scalars. -> Sample [B].
    """
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    t_max = buf.horizon
    k_idx, k_fut, k_rel = jax.random.split(rng, 3)
    ep, t, total = _draw(buf, k_idx, batch_size)
    end = jnp.maximum(buf.end[ep], t + 1)
    t_fut = jax.random.randint(k_fut, (batch_size,), t + 1, end + 1, dtype=jnp.int32)
    t_fut = jnp.minimum(t_fut, t_max)
    relabel = jax.random.uniform(k_rel, (batch_size,)) < future_p

    next_ag = buf.ag[ep, t + 1]
    goal = jnp.where(relabel[:, None], buf.ag[ep, t_fut], buf.goal[ep, t])
    success = (jnp.linalg.norm(next_ag - goal, axis=-1) <= success_radius).astype(jnp.float32)
    return Sample(
        obs=buf.obs[ep, t],
        next_obs=buf.obs[ep, t + 1],
        ag=buf.ag[ep, t],
        next_ag=next_ag,
        goal=goal,
        action=buf.action[ep, t],
        success=success,
        done=success,
        relabelled=relabel,
        episode=ep,
        t=t,
        goal_t=jnp.where(relabel, t_fut, t),
        valid=jnp.broadcast_to(total > 0, (batch_size,)),
    )


def sample_mixed(buf_a: ReplayBuffer, buf_b: ReplayBuffer, rng: jax.Array, batch_size: int,
                 frac_b: float = 0.2, future_p: float = 0.8, *,
                 success_radius: float) -> Sample:
    """B rows: the last round(frac_b·B) from buf_b when it holds any valid transition, the rest
    (or all, when b is empty) from buf_a. Static shapes: B rows are drawn from a and
    round(frac_b·B) from b, then selected. frac_b: static float in [0, 1].
    The two buffers must share O, G, A (their capacity and horizon may differ).
    """
    if not 0.0 <= frac_b <= 1.0:
        raise ValueError(f"frac_b={frac_b} must be in [0, 1]")
    for name in ("obs", "ag", "action"):
        sa, sb = getattr(buf_a, name).shape[-1], getattr(buf_b, name).shape[-1]
        if sa != sb:
            raise ValueError(f"sample_mixed: {name} width {sa} (a) != {sb} (b)")
    n_b = int(round(frac_b * batch_size))
    k_a, k_b = jax.random.split(rng)
    sa = sample(buf_a, k_a, batch_size, future_p, success_radius=success_radius)
    if n_b == 0:
        return sa
    sb = sample(buf_b, k_b, n_b, future_p, success_radius=success_radius)
    use_b = sb.valid[0]

    def mix(xa, xb):
        tail = jnp.where(use_b, xb, xa[batch_size - n_b:])
        return jnp.concatenate([xa[: batch_size - n_b], tail], axis=0)

    return jax.tree.map(mix, sa, sb)


def first_success(ag: jax.Array, goal: jax.Array, success_radius: float) -> jax.Array:
    """Index of the first transition that reaches its goal, T if none.

    ag [E, T+1, G], goal [E, T, G] -> [E] int32: min t with ‖ag[t+1] − goal[t]‖ <= radius.
    A split for the main / post-success buffers is then (0, k+1) and (k+1, T).
    """
    if ag.shape[:-2] != goal.shape[:-2] or ag.shape[-2] != goal.shape[-2] + 1:
        raise ValueError(f"first_success: ag {ag.shape} and goal {goal.shape} do not match")
    hit = jnp.linalg.norm(ag[..., 1:, :] - goal, axis=-1) <= success_radius
    t = goal.shape[-2]
    return jnp.where(jnp.any(hit, axis=-1), jnp.argmax(hit, axis=-1), t).astype(jnp.int32)
