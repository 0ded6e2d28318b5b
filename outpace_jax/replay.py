"""FIFO replay buffers counted in transitions, on device, with 'future' HER relabelling
(REFERENCE §2: every buffer of the reference is a transition FIFO).

    buf = replay.init(capacity=10_000, obs_size=6, goal_size=2, action_size=2)
    buf = replay.add_episodes(buf, obs, ag, goal, action, start, end)   # E episodes at once
    s = replay.sample(buf, rng, 512, future_p=0.8, success_radius=0.5)
    s = replay.sample_mixed(main, post, rng, 512, frac_b=0.2, success_radius=0.5)

A buffer is a ring of N transitions — obs, next_obs [N, O], ag, next_ag [N, G], goal [N, G],
action [N, A] — written oldest first, so a window of B_f's 10k transitions is exactly the last
10k, however the episodes were cut. Episodes arrive trajectory-shaped with a valid range
[start, end) each (transition t = (obs[t], action[t], obs[t+1])); OUTPACE's buffers each keep
their part of an episode: the main buffer and B_f the part before the agent first reaches its
curriculum goal, the post-success buffer the rest. A stored range is one HER segment: each
transition keeps `remaining`, how many later transitions of its segment follow it in the ring.

Sampling is uniform over the stored transitions. With probability future_p the goal is replaced
by next_ag of a strictly later transition of the same segment, uniform over them, or by the
transition's own next_ag when it is its segment's last (the reference's 'future' rule, 0.8);
success = done = ‖next_ag − goal‖ ≤ success_radius is recomputed for every row. A later
transition of a segment is newer than every earlier one, so it is still stored whenever they
are: relabelled goals never point at overwritten data.

Empty buffers: `sample` never NaNs; it returns rows gathered from slot 0 (zeros before anything
was added) with `valid = False`. `sample_mixed` falls back to buffer a when b holds fewer
transitions than its share (as the reference does); the caller must not train on rows with
`valid = False` (only possible while buffer a itself is empty).

Memory (float32, int32 counters): bytes = N·4·(2O + 3G + A + 1) + 8 (`nbytes`). The reference's
3M-transition main buffer for a point maze (O = 6, G = 2, A = 2) is 252 MB. `add_episodes`
writes with scatter: donate the buffer (`jax.jit(..., donate_argnums=0)`) so XLA updates it in
place instead of copying it.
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
    """Ring of N transitions. ptr: next slot to write; size: filled slots (the first `size`)."""

    obs: jax.Array  # [N, O]
    next_obs: jax.Array  # [N, O]
    ag: jax.Array  # [N, G]
    next_ag: jax.Array  # [N, G]
    goal: jax.Array  # [N, G]
    action: jax.Array  # [N, A]
    remaining: jax.Array  # [N] int32: later transitions of the same segment
    ptr: jax.Array  # [] int32
    size: jax.Array  # [] int32

    @property
    def capacity(self) -> int:
        return self.obs.shape[0]


@struct.dataclass
class Sample:
    """A relabelled batch of B transitions from one buffer (or two, `sample_mixed`).

    obs, next_obs: [B, O] raw observations; ag, next_ag: [B, G]; goal: [B, G] (relabelled);
    action: [B, A]; success, done: [B] float32 (1.0 iff ‖next_ag − goal‖ <= radius);
    relabelled: [B] bool; index: [B] int32 ring slot of the transition; ahead: [B] int32, how
    many slots after it the relabelled goal's transition sits (0: its own next_ag, or not
    relabelled); valid: [B] bool (False only when the source buffer was empty; such rows are
    zeros from slot 0).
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
    index: jax.Array
    ahead: jax.Array
    valid: jax.Array


def nbytes(capacity: int, obs_size: int, goal_size: int, action_size: int) -> int:
    """Device bytes of a buffer `init` would allocate (float32 data, int32 counters)."""
    return capacity * 4 * (2 * obs_size + 3 * goal_size + action_size + 1) + 8


def init(capacity: int, obs_size: int, goal_size: int, action_size: int) -> ReplayBuffer:
    """Empty buffer of `capacity` transitions."""
    for name, v in [("capacity", capacity), ("obs_size", obs_size),
                    ("goal_size", goal_size), ("action_size", action_size)]:
        if int(v) < 1:
            raise ValueError(f"{name}={v} must be >= 1")
    n, f32 = capacity, jnp.float32
    return ReplayBuffer(
        obs=jnp.zeros((n, obs_size), f32),
        next_obs=jnp.zeros((n, obs_size), f32),
        ag=jnp.zeros((n, goal_size), f32),
        next_ag=jnp.zeros((n, goal_size), f32),
        goal=jnp.zeros((n, goal_size), f32),
        action=jnp.zeros((n, action_size), f32),
        remaining=jnp.zeros((n,), jnp.int32),
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def add_episodes(buf: ReplayBuffer, obs: jax.Array, ag: jax.Array, goal: jax.Array,
                 action: jax.Array, start: jax.Array, end: jax.Array) -> ReplayBuffer:
    """Append the valid transitions of E episodes, episode by episode, oldest overwritten first.

    obs [E, T+1, O], ag [E, T+1, G], goal [E, T, G], action [E, T, A], start/end [E] int
    (valid transitions t ∈ [start, end); clipped to 0 <= start <= end <= T; start == end adds
    nothing). When the call brings more than N transitions, only its newest N are kept.
    """
    e, t = goal.shape[0], goal.shape[1]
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
    n = buf.capacity
    start = jnp.clip(jnp.asarray(start, jnp.int32), 0, t)
    end = jnp.clip(jnp.asarray(end, jnp.int32), start, t)
    steps = jnp.arange(t, dtype=jnp.int32)[None]
    keep = ((steps >= start[:, None]) & (steps < end[:, None])).reshape(-1)  # [E·T]
    rank = jnp.cumsum(keep.astype(jnp.int32)) - 1
    total = jnp.sum(keep.astype(jnp.int32))
    # Only the newest N of this call fit; an index of N is out of range and dropped.
    keep = keep & (rank >= total - n)
    slot = jnp.where(keep, (buf.ptr + rank) % n, n)

    def put(dst, src):
        return dst.at[slot].set(src.reshape((e * t,) + src.shape[2:]).astype(dst.dtype),
                                mode="drop")

    remaining = (end[:, None] - 1 - steps).reshape(-1)
    return buf.replace(
        obs=put(buf.obs, obs[:, :-1]),
        next_obs=put(buf.next_obs, obs[:, 1:]),
        ag=put(buf.ag, ag[:, :-1]),
        next_ag=put(buf.next_ag, ag[:, 1:]),
        goal=put(buf.goal, goal),
        action=put(buf.action, action),
        remaining=buf.remaining.at[slot].set(remaining, mode="drop"),
        ptr=((buf.ptr + total) % n).astype(jnp.int32),
        size=jnp.minimum(buf.size + total, n).astype(jnp.int32),
    )


def num_transitions(buf: ReplayBuffer) -> jax.Array:
    """Transitions stored: [] int32."""
    return buf.size


def _draw(buf: ReplayBuffer, rng: jax.Array, n: int) -> jax.Array:
    """n slots uniform over the stored transitions (slot 0 when empty): [n] int32."""
    return jax.random.randint(rng, (n,), 0, jnp.maximum(buf.size, 1), dtype=jnp.int32)


def sample_achieved(buf: ReplayBuffer, rng: jax.Array, n: int) -> jax.Array:
    """n achieved goals ag of stored transitions, uniform over them: [n, G] (zeros if empty)."""
    return buf.ag[_draw(buf, rng, n)]


def sample(buf: ReplayBuffer, rng: jax.Array, batch_size: int, future_p: float = 0.8, *,
           success_radius: float) -> Sample:
    """B transitions uniform over the stored ones, HER-relabelled ('future', prob future_p).

    batch_size: static B; future_p, success_radius: floats or traced scalars. -> Sample [B].
    """
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    k_idx, k_fut, k_rel = jax.random.split(rng, 3)
    idx = _draw(buf, k_idx, batch_size)
    left = buf.remaining[idx]
    # 1 + ⌊u·left⌋ is uniform on {1, …, left}; 0 for a segment's last transition.
    u = jax.random.uniform(k_fut, (batch_size,))
    ahead = jnp.where(left > 0, 1 + jnp.minimum((u * left).astype(jnp.int32), left - 1), 0)
    relabel = jax.random.uniform(k_rel, (batch_size,)) < future_p
    ahead = jnp.where(relabel, ahead, 0)
    next_ag = buf.next_ag[idx]
    goal = jnp.where(relabel[:, None], buf.next_ag[(idx + ahead) % buf.capacity], buf.goal[idx])
    success = (jnp.linalg.norm(next_ag - goal, axis=-1) <= success_radius).astype(jnp.float32)
    return Sample(
        obs=buf.obs[idx],
        next_obs=buf.next_obs[idx],
        ag=buf.ag[idx],
        next_ag=next_ag,
        goal=goal,
        action=buf.action[idx],
        success=success,
        done=success,
        relabelled=relabel,
        index=idx,
        ahead=ahead,
        valid=jnp.broadcast_to(buf.size > 0, (batch_size,)),
    )


def sample_mixed(buf_a: ReplayBuffer, buf_b: ReplayBuffer, rng: jax.Array, batch_size: int,
                 frac_b: float = 0.2, future_p: float = 0.8, *,
                 success_radius: float) -> Sample:
    """B rows: the last round(frac_b·B) from buf_b once it holds at least that many
    transitions, the rest (or all, before) from buf_a. Static shapes: B rows are drawn from a
    and round(frac_b·B) from b, then selected. frac_b: static float in [0, 1].
    The two buffers must share O, G, A (their capacities may differ).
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
    use_b = buf_b.size >= n_b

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
