"""Meta-NML: the amortised CNML classifier p_CNML(e=1|s) of OUTPACE (paper Eq. 3, Alg. 2).

The model is a plain ReLU MLP ``goal_dim → hidden… → 2 logits`` stored as a list of ``(W, b)``
pairs (``W: [d_in, d_out]``), so that the structure of one SGD step can be used directly.

Inner ("finetune") loss of a query ``q`` with proposed label ``c`` (REFERENCE §2)::

    L(θ) = Σ_i w_i CE(f_θ(x_i), y_i) / Σ_i w_i     over {(q, c, w=1/32)} ∪ 63 context points,
    w_i = exp(−2.3 ‖x_i − q‖)                          (for the context points)

``predict``: for every query and both labels one SGD step ``θ'_c = θ − α ∇L``, then
``p_c = softmax(f_θ'_c(q))_c`` and ``p(e=1|q) = p_1 / (p_0 + p_1)``.

Two implementations of ``predict`` compute the same function:

- ``naive``: ``vmap`` over (query, label) of ``grad`` → SGD step → forward; chunked with
  ``lax.map``. It materialises one weight copy per (query, label).
- ``fast``: never materialises adapted weights. With softmax over two classes,
  ∂CE/∂logits = (p_1 − y)·(−1, 1), so the back-propagated signal of every point at layer l is
  ``(p_1 − y) u_l(x)`` with ``u_l`` the backprop of (−1, 1) through the *unadapted* net. The
  SGD step changes layer l by ``ΔW_l = −α Σ_i a_i (p_1,i − y_i) h_{l−1,i}ᵀ u_{l,i}``
  (a_i = normalised weights), a rank ≤ 64 update, so at any input the adapted pre-activation is
  ``z'_l = h'_{l−1} W_l + b_l − α Σ_i a_i (p_1,i − y_i)(h'_{l−1}·h_{l−1,i} + 1) u_{l,i}``.
  ``h_{l−1,i}`` and ``u_{l,i}`` of every pool point are computed once and shared by all queries;
  each query adds its own term (its own activations, weight 1/32, label c). The per-query work
  is then dense matmuls against the pool (``pool_mode="dense"``: dots with all M pool rows, and
  a scatter-added [Q, M] coefficient matrix times the pool, exact for repeated indices) or
  gathers of the 63 rows (``"gather"``: batched matmuls on the gathered rows; ``"fused"``:
  multiply + reduce, which XLA can fuse with the gather so the rows are not written out).

Inputs are multiplied by ``config.input_scale`` first; distances are measured in that scaled
space (the reference feeds scaled goals to meta-NML, so its distances are scaled too).

Context sampling follows the reference: every query draws, for each of its two labels
separately, ``n_context`` distinct pool points (uniform without replacement, as a permutation
of the pool does). Explicit indices are accepted too: [K] (the same points for every query and
label), [Q, K] (per query, shared by its labels) or [Q, 2, K] (per query and label); both
implementations give the same numbers for the same indices.

Meta-training (Alg. 2): second-order MAML through ``jax.grad`` of the inner SGD step, Adam with
the learning rate as a pytree leaf of the state, ``tasks_per_step`` tasks ``vmap``ped per step.
Outer loss per task: normalised weighted CE over ``n_outer`` positives + ``n_outer`` negatives
(weights exp(−2.3‖x − q‖)) plus the query with its proposed label at weight 0.5.

Curriculum helpers (paper Eq. 6, 7, 11): ``eta_ucert``, ``eta_guidance``, ``soft_cross_entropy``,
``curriculum_cost``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Sequence
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
import optax

Params = list  # list[tuple[W [d_in, d_out], b [d_out]]]


@dataclasses.dataclass(frozen=True)
class CNMLConfig:
    """Static meta-NML configuration (defaults: the paper and REFERENCE §2).

    ``chunk_size`` bounds the naive path (one weight copy per (query, label) lives at a time per
    chunk row); ``fast_chunk_size`` bounds the fast path ([chunk, M] and [chunk, 2, H] buffers;
    ``pool_mode="gather"`` also [chunk, n_context, H]). Chunks are balanced, so Q is padded by
    less than the number of chunks.
    """

    hidden: tuple[int, ...] = (2048, 2048)
    inner_lr: float = 0.01
    n_context: int = 63
    query_weight: float = 1.0 / 32.0
    dist_scale: float = 2.3
    outer_query_weight: float = 0.5
    n_outer: int = 1023  # per class in the outer (meta-test) set of each task
    tasks_per_step: int = 16
    second_order: bool = True
    meta_lr: float = 1e-3
    input_scale: float = 1.0
    impl: Literal["auto", "fast", "naive"] = "auto"
    pool_mode: Literal["auto", "dense", "gather", "fused"] = "auto"
    precision: str | None = None  # jax.default_matmul_precision while tracing; None: ambient
    chunk_size: int = 64
    fast_chunk_size: int = 2048

    def __post_init__(self):
        if len(self.hidden) < 1 or any(int(h) < 1 for h in self.hidden):
            raise ValueError(f"hidden must be a non-empty tuple of positive ints, "
                             f"got {self.hidden}")
        if self.n_context < 1:
            raise ValueError(f"n_context must be >= 1, got {self.n_context}")
        if self.n_outer < 1:
            raise ValueError(f"n_outer must be >= 1, got {self.n_outer}")
        if self.tasks_per_step < 1:
            raise ValueError(f"tasks_per_step must be >= 1, got {self.tasks_per_step}")
        if self.impl not in ("auto", "fast", "naive"):
            raise ValueError(f"impl must be 'auto', 'fast' or 'naive', got {self.impl!r}")
        if self.pool_mode not in ("auto", "dense", "gather", "fused"):
            raise ValueError(f"pool_mode must be 'auto', 'dense', 'gather' or 'fused', "
                             f"got {self.pool_mode!r}")
        if self.chunk_size < 1 or self.fast_chunk_size < 1:
            raise ValueError(
                f"chunk sizes must be >= 1, got {self.chunk_size}, {self.fast_chunk_size}")


@flax.struct.dataclass
class CNMLState:
    """Learner state. ``meta_lr`` is a leaf so a sweep can ``vmap`` over it."""

    params: Params
    opt_state: optax.OptState
    step: jnp.ndarray  # [] int32, meta-train steps taken
    meta_lr: jnp.ndarray  # [] float32


@flax.struct.dataclass
class MetaNMLData:
    """Meta-training data: positives (G+ samples, e=1) and negatives (buffer achieved goals)."""

    pos: jnp.ndarray  # [P, D]
    neg: jnp.ndarray  # [N, D]


# --------------------------------------------------------------------------------------------
# network


def init_params(rng: jax.Array, config: CNMLConfig, input_dim: int) -> Params:
    """PyTorch ``nn.Linear`` default init (U(±1/√fan_in) for W and b), like the reference.

    Returns a list of (W [d_in, d_out], b [d_out]) for ``input_dim → hidden… → 2``.
    """
    if input_dim < 1:
        raise ValueError(f"input_dim must be >= 1, got {input_dim}")
    sizes = (int(input_dim), *map(int, config.hidden), 2)
    keys = jax.random.split(rng, len(sizes) - 1)
    params = []
    for k, d_in, d_out in zip(keys, sizes[:-1], sizes[1:], strict=True):
        kw, kb = jax.random.split(k)
        bound = 1.0 / math.sqrt(d_in)
        w = jax.random.uniform(kw, (d_in, d_out), jnp.float32, -bound, bound)
        b = jax.random.uniform(kb, (d_out,), jnp.float32, -bound, bound)
        params.append((w, b))
    return params


def init(rng: jax.Array, config: CNMLConfig, input_dim: int) -> CNMLState:
    """Fresh learner state: params (see ``init_params``), Adam state, step 0, meta_lr leaf."""
    params = init_params(rng, config, input_dim)
    return CNMLState(params=params, opt_state=_adam().init(params),
                     step=jnp.zeros((), jnp.int32),
                     meta_lr=jnp.asarray(config.meta_lr, jnp.float32))


def _adam() -> optax.GradientTransformation:
    # The lr is applied by hand from the state leaf, so only the moment estimates live here.
    return optax.scale_by_adam()


def _dense(h: jnp.ndarray, w: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """h [..., d_in] @ w [d_in, d_out] + b [d_out] with explicit broadcasting."""
    z = h @ w
    return z + b.reshape((1,) * (z.ndim - 1) + b.shape)


def mlp_apply(params: Params, x: jnp.ndarray) -> jnp.ndarray:
    """Logits [..., 2] of inputs x [..., D] (already scaled)."""
    h = x
    for i, (w, b) in enumerate(params):
        h = _dense(h, w, b)
        if i < len(params) - 1:
            h = jax.nn.relu(h)
    return h


def _weighted_ce(params: Params, x: jnp.ndarray, y: jnp.ndarray, w: jnp.ndarray) -> jnp.ndarray:
    """Σ w·CE / Σ w for x [B, D], integer labels y [B], weights w [B]."""
    logp = jax.nn.log_softmax(mlp_apply(params, x), axis=-1)
    ce = -jnp.take_along_axis(logp, y[:, None].astype(jnp.int32), axis=-1)[:, 0]
    return jnp.sum(w * ce) / jnp.sum(w)


def _dist_weights(x: jnp.ndarray, q: jnp.ndarray, config: CNMLConfig) -> jnp.ndarray:
    """exp(−dist_scale ‖x − q‖) for x [..., B, D], q [..., D] → [..., B]."""
    d = jnp.sqrt(jnp.sum(jnp.square(x - q[..., None, :]), axis=-1))
    return jnp.exp(-config.dist_scale * d)


def _precision(config: CNMLConfig):
    """Context manager applying ``config.precision`` to the matmuls traced inside it."""
    if config.precision is None:
        return contextlib.nullcontext()
    return jax.default_matmul_precision(config.precision)


def _check_dim(params: Params, x: jnp.ndarray, name: str) -> None:
    d = params[0][0].shape[0]
    if x.ndim != 2 or x.shape[1] != d:
        raise ValueError(f"{name} must have shape [N, {d}], got {x.shape}")


# --------------------------------------------------------------------------------------------
# inner step / task loss (used by meta-training and the naive predict)


def inner_adapt(params: Params, x: jnp.ndarray, y: jnp.ndarray, w: jnp.ndarray,
                inner_lr: float | jnp.ndarray, first_order: bool = False) -> Params:
    """One SGD step θ' = θ − α ∇_θ [Σ w CE / Σ w] on x [B, D], y [B], w [B].

    With ``first_order`` the step is a constant for outer differentiation (FO-MAML).
    """
    g = jax.grad(_weighted_ce)(params, x, y, w)
    if first_order:
        g = jax.lax.stop_gradient(g)
    return jax.tree.map(lambda p, gi: p - inner_lr * gi, params, g)


def task_loss(params: Params, inner_x: jnp.ndarray, inner_y: jnp.ndarray, inner_w: jnp.ndarray,
              outer_x: jnp.ndarray, outer_y: jnp.ndarray, outer_w: jnp.ndarray,
              inner_lr: float | jnp.ndarray, second_order: bool = True) -> jnp.ndarray:
    """MAML loss of one task: outer weighted CE at θ' = inner_adapt(θ).

    inner_*: [B_in, D], [B_in], [B_in]; outer_*: [B_out, D], [B_out], [B_out] (scaled inputs).
    ``jax.grad`` of this w.r.t. ``params`` is the (second-order unless told otherwise) meta-grad.
    """
    adapted = inner_adapt(params, inner_x, inner_y, inner_w, inner_lr, not second_order)
    return _weighted_ce(adapted, outer_x, outer_y, outer_w)


# --------------------------------------------------------------------------------------------
# task construction


def _sample_balanced(rng: jax.Array, data: MetaNMLData, n: int, scale: float
                     ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """n points drawn with replacement from the class-balanced dataset → x [n, D], y [n]."""
    kc, kp, kn = jax.random.split(rng, 3)
    y = jax.random.bernoulli(kc, 0.5, (n,)).astype(jnp.int32)
    ip = jax.random.randint(kp, (n,), 0, data.pos.shape[0])
    ineg = jax.random.randint(kn, (n,), 0, data.neg.shape[0])
    x = jnp.where(y[:, None] == 1, data.pos[ip], data.neg[ineg]) * scale
    return x, y


def make_task(rng: jax.Array, data: MetaNMLData, qx: jnp.ndarray, qy: jnp.ndarray,
              config: CNMLConfig) -> tuple[jnp.ndarray, ...]:
    """Inner and outer sets of the task (query qx [D] already scaled, proposed label qy []).

    Inner: (qx, qy, query_weight) + n_context balanced points with weights exp(−2.3‖x − q‖).
    Outer: n_outer positives + n_outer negatives (same weights) + (qx, qy, outer_query_weight).
    Returns inner_x [1+K, D], inner_y, inner_w, outer_x [1+2·n_outer, D], outer_y, outer_w.
    """
    k_ctx, k_op, k_on = jax.random.split(rng, 3)
    s = config.input_scale
    cx, cy = _sample_balanced(k_ctx, data, config.n_context, s)
    inner_x = jnp.concatenate([qx[None], cx], 0)
    inner_y = jnp.concatenate([qy[None].astype(jnp.int32), cy], 0)
    inner_w = jnp.concatenate([jnp.full((1,), config.query_weight, jnp.float32),
                               _dist_weights(cx, qx, config)], 0)
    n = config.n_outer
    ox = jnp.concatenate([
        qx[None],
        data.pos[jax.random.randint(k_op, (n,), 0, data.pos.shape[0])] * s,
        data.neg[jax.random.randint(k_on, (n,), 0, data.neg.shape[0])] * s,
    ], 0)
    oy = jnp.concatenate([qy[None].astype(jnp.int32), jnp.ones((n,), jnp.int32),
                          jnp.zeros((n,), jnp.int32)], 0)
    ow = jnp.concatenate([jnp.full((1,), config.outer_query_weight, jnp.float32),
                          _dist_weights(ox[1:], qx, config)], 0)
    return inner_x, inner_y, inner_w, ox, oy, ow


# --------------------------------------------------------------------------------------------
# meta-training


def _train_on_tasks(state: CNMLState, data: MetaNMLData, task_x: jnp.ndarray,
                    task_y: jnp.ndarray, rng: jax.Array, config: CNMLConfig
                    ) -> tuple[CNMLState, dict]:
    """One Adam step on the mean MAML loss of tasks (task_x [T, D] scaled, task_y [T])."""
    keys = jax.random.split(rng, task_x.shape[0])
    tasks = jax.vmap(lambda k, x, y: make_task(k, data, x, y, config))(keys, task_x, task_y)

    def meta_loss(params):
        losses = jax.vmap(lambda *t: task_loss(params, *t, config.inner_lr,
                                               config.second_order))(*tasks)
        return jnp.mean(losses)

    loss, grads = jax.value_and_grad(meta_loss)(state.params)
    updates, opt_state = _adam().update(grads, state.opt_state, state.params)
    params = jax.tree.map(lambda p, u: p - state.meta_lr * u, state.params, updates)
    gnorm = optax.tree.norm(grads)
    new = state.replace(params=params, opt_state=opt_state, step=state.step + 1)
    return new, {"cnml/meta_loss": loss, "cnml/grad_norm": gnorm}


def _check_data(state: CNMLState, data: MetaNMLData) -> MetaNMLData:
    _check_dim(state.params, data.pos, "data.pos")
    _check_dim(state.params, data.neg, "data.neg")
    return MetaNMLData(jnp.asarray(data.pos, jnp.float32), jnp.asarray(data.neg, jnp.float32))


def meta_train_step(state: CNMLState, data: MetaNMLData, rng: jax.Array,
                    config: CNMLConfig) -> tuple[CNMLState, dict]:
    """One meta-step on ``tasks_per_step`` random tasks (balanced query class, label 0/1 each
    with probability 1/2). data: pos [P, D], neg [N, D]. Returns (state, metrics)."""
    data = _check_data(state, data)
    k_task, k_lab, k_rest = jax.random.split(rng, 3)
    qx, _ = _sample_balanced(k_task, data, config.tasks_per_step, config.input_scale)
    qy = jax.random.bernoulli(k_lab, 0.5, (config.tasks_per_step,)).astype(jnp.int32)
    with _precision(config):
        return _train_on_tasks(state, data, qx, qy, k_rest, config)


def meta_train_epoch(state: CNMLState, data: MetaNMLData, rng: jax.Array,
                     config: CNMLConfig, n_points: int = 512) -> tuple[CNMLState, dict]:
    """One epoch (Alg. 2): n_points points (half positives, half negatives) × 2 labels =
    2·n_points tasks in random order, ``lax.scan`` over steps of ``tasks_per_step`` vmapped tasks.

    ``2·n_points`` must be a multiple of ``tasks_per_step``. Metrics are epoch means.
    """
    data = _check_data(state, data)
    t = config.tasks_per_step
    if n_points < 2 or (2 * n_points) % t:
        raise ValueError(f"2*n_points must be a positive multiple of tasks_per_step={t}, "
                         f"got n_points={n_points}")
    k_p, k_n, k_perm, k_steps = jax.random.split(rng, 4)
    n_pos = n_points // 2
    n_neg = n_points - n_pos
    xs = jnp.concatenate([
        data.pos[jax.random.randint(k_p, (n_pos,), 0, data.pos.shape[0])],
        data.neg[jax.random.randint(k_n, (n_neg,), 0, data.neg.shape[0])]], 0)
    xs = jnp.concatenate([xs, xs], 0) * config.input_scale
    ys = jnp.concatenate([jnp.zeros((n_points,), jnp.int32), jnp.ones((n_points,), jnp.int32)])
    perm = jax.random.permutation(k_perm, 2 * n_points)
    n_steps = 2 * n_points // t
    xs = xs[perm].reshape(n_steps, t, -1)
    ys = ys[perm].reshape(n_steps, t)
    keys = jax.random.split(k_steps, n_steps)

    def body(s, inp):
        x, y, k = inp
        return _train_on_tasks(s, data, x, y, k, config)

    with _precision(config):
        state, metrics = jax.lax.scan(body, state, (xs, ys, keys))
    return state, jax.tree.map(jnp.mean, metrics)


# --------------------------------------------------------------------------------------------
# inference


def context_from_data(data: MetaNMLData) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The finetune pool for ``predict`` from meta-training data: (x [P+N, D], y [P+N])."""
    x = jnp.concatenate([data.pos, data.neg], 0)
    y = jnp.concatenate([jnp.ones((data.pos.shape[0],), jnp.int32),
                         jnp.zeros((data.neg.shape[0],), jnp.int32)])
    return x, y


def sample_context_indices(rng: jax.Array, n_queries: int, pool_size: int, n_context: int
                           ) -> jnp.ndarray:
    """Reference semantics: for every query and each of its two labels, n_context distinct pool
    indices, uniform without replacement (the top n_context of i.i.d. uniform keys, i.e. the
    head of a random permutation) → int32 [Q, 2, n_context]. Requires n_context <= pool_size."""
    if n_context > pool_size:
        raise ValueError(f"n_context={n_context} exceeds the pool's {pool_size} points "
                         "(drawn without replacement)")
    keys = jax.random.uniform(rng, (n_queries, 2, pool_size))
    return jax.lax.top_k(keys, n_context)[1].astype(jnp.int32)


def _chunks(n: int, chunk: int) -> tuple[int, int]:
    """(number of chunks, balanced chunk size) covering n items."""
    n_chunks = max(1, -(-n // chunk))
    return n_chunks, -(-n // n_chunks)


def _chunked_map(fn, n: int, chunk: int, *arrays):
    """lax.map of fn over balanced chunks of the leading axis of arrays; result [n, ...]."""
    n_chunks, size = _chunks(n, chunk)
    pad = n_chunks * size - n

    def prep(a):
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], 0)
        return a.reshape(n_chunks, size, *a.shape[1:])

    out = jax.lax.map(lambda args: fn(*args), tuple(prep(a) for a in arrays))
    return out.reshape(n_chunks * size, *out.shape[2:])[:n]


def _combine(logp1_of_1: jnp.ndarray, logp0_of_0: jnp.ndarray) -> jnp.ndarray:
    """p_1/(p_0 + p_1) from log p_1 (label-1 model) and log p_0 (label-0 model)."""
    return jax.nn.sigmoid(logp1_of_1 - logp0_of_0)


def _predict_naive(params: Params, q: jnp.ndarray, cx: jnp.ndarray, cy: jnp.ndarray,
                   idx: jnp.ndarray, config: CNMLConfig) -> jnp.ndarray:
    """q [Q, D] scaled; pool cx [M, D] scaled, cy [M]; idx [Q, 2, K] → p [Q]."""

    def one(qi, ii, label):
        x = jnp.concatenate([qi[None], cx[ii]], 0)
        y = jnp.concatenate([label[None], cy[ii]], 0)
        w = jnp.concatenate([jnp.full((1,), config.query_weight, jnp.float32),
                             _dist_weights(cx[ii], qi, config)], 0)
        adapted = inner_adapt(params, x, y, w, config.inner_lr, first_order=True)
        return jax.nn.log_softmax(mlp_apply(adapted, qi))[label]

    labels = jnp.arange(2, dtype=jnp.int32)
    # idx [C, 2, K]: each label of a query has its own context points.
    per_label = jax.vmap(jax.vmap(one, (None, 0, 0)), (0, 0, None))

    def chunk(qc, ic):
        lp = per_label(qc, ic, labels)  # [C, 2]
        return _combine(lp[:, 1], lp[:, 0])

    return _chunked_map(chunk, q.shape[0], config.chunk_size, q, idx)


def _forward_trace(params: Params, x: jnp.ndarray):
    """Unadapted pass at x [B, D]: inputs h_{l-1} to every layer, backprop signals u_l of the
    logit direction (−1, 1), and p_1. Returns (hs [L × [B, d_{l-1}]], us [L × [B, d_l]], p1 [B]).
    """
    hs, masks = [], []
    h = x
    for i, (w, b) in enumerate(params):
        hs.append(h)
        z = _dense(h, w, b)
        if i < len(params) - 1:
            masks.append(z > 0)
            h = jax.nn.relu(z)
        else:
            h = z
    p1 = jax.nn.sigmoid(h[:, 1] - h[:, 0])
    u = jnp.broadcast_to(jnp.array([-1.0, 1.0], jnp.float32), (x.shape[0], 2))
    us = [u]
    for i in range(len(params) - 1, 0, -1):
        u = jnp.where(masks[i - 1], u @ params[i][0].T, 0.0)
        us.append(u)
    return hs, us[::-1], p1


def _pool_dot(h: jnp.ndarray, pool: jnp.ndarray, idx: jnp.ndarray, mode: str) -> jnp.ndarray:
    """h [C, 1 or L, d] · pool[idx] → [C, L, K] for pool [M, d], idx [C, L, K] (L labels)."""
    if mode == "dense":
        full = jnp.broadcast_to(h @ pool.T, (*idx.shape[:2], pool.shape[0]))  # [C, L, M]
        return jnp.take_along_axis(full, idx, axis=2)
    g = pool[idx]  # [C, L, K, d]
    if mode == "gather":
        return jnp.einsum("cld,clkd->clk", jnp.broadcast_to(h, (*idx.shape[:2], h.shape[-1])), g)
    return jnp.sum(h[:, :, None, :] * g, axis=-1)


def _pool_combine(coef: jnp.ndarray, pool: jnp.ndarray, idx: jnp.ndarray, mode: str
                  ) -> jnp.ndarray:
    """Σ_k coef[c, l, k] pool[idx[c, l, k]] → [C, L, d] for coef, idx [C, L, K], pool [M, d]."""
    c, nl, k = coef.shape
    if mode == "dense":
        rows = jnp.broadcast_to(jnp.arange(c)[:, None, None], coef.shape)
        labs = jnp.broadcast_to(jnp.arange(nl)[None, :, None], coef.shape)
        # Scatter-add, so repeated indices (explicit indices may repeat) add up.
        full = jnp.zeros((c, nl, pool.shape[0]), coef.dtype).at[rows, labs, idx].add(coef)
        return full @ pool
    g = pool[idx]  # [C, L, K, d]
    if mode == "gather":
        return jnp.einsum("clk,clkd->cld", coef, g)
    return jnp.sum(coef[..., None] * g, axis=2)


@flax.struct.dataclass
class PreparedContext:
    """A finetune pool plus its query-independent fast-path quantities (``prepare_context``).

    Valid only for the params it was prepared with. Pass it to ``predict`` in place of (x, y)
    when several ``predict`` calls share a pool and params (e.g. small batches of queries in a
    rollout loop), so the pool's forward/backward pass (≈ 2·M·H² multiply-adds) is done once.
    """

    x: jnp.ndarray  # [M, D], already multiplied by input_scale
    y: jnp.ndarray  # [M] int32
    h: list  # per layer l: the pool's input to layer l, [M, d_{l−1}]
    su: list  # per hidden layer l: (p_1 − y)·u_l, [M, d_l]
    s: jnp.ndarray  # [M] p_1 − y


def prepare_context(params: Params, context: Sequence[jnp.ndarray],
                    config: CNMLConfig) -> PreparedContext:
    """Scale the pool (x [M, D] raw, y [M]) and run its unadapted trace once for ``params``."""
    cx, cy = context
    _check_dim(params, cx, "context x")
    if cy.shape != (cx.shape[0],):
        raise ValueError(f"context y must have shape [{cx.shape[0]}], got {cy.shape}")
    x = jnp.asarray(cx, jnp.float32) * config.input_scale
    y = jnp.asarray(cy, jnp.int32)
    with _precision(config):
        h, u, p1 = _forward_trace(params, x)
        s = p1 - y.astype(jnp.float32)
        su = [s[:, None] * ul for ul in u[:-1]]
    return PreparedContext(x=x, y=y, h=h, su=su, s=s)


def _predict_fast(params: Params, q: jnp.ndarray, pool: PreparedContext, idx: jnp.ndarray,
                  config: CNMLConfig, pool_mode: str) -> jnp.ndarray:
    """Low-rank form of ``_predict_naive``: q [Q, D] scaled, idx [Q, 2, K] → p [Q].

    With g_i = a_i (p_1,i − y_i) and u_{l,i} the unadapted backprop of (−1, 1), for each query
    and label c: z'_l = h'_{l−1} W_l + b_l − α [Σ_ctx g_i (h'_{l−1}·h_{l−1,i} + 1) u_{l,i}
    + a_q (p_1(q) − c)(h'_{l−1}·h_{l−1}(q) + 1) u_l(q)], h'_0 = q.
    """
    lr = config.inner_lr
    n_layers = len(params)
    sign = jnp.array([-1.0, 1.0], jnp.float32)
    # Shared by every query: the pool's activations and (p_1 − y)-scaled backprop signals.
    cx, pool_h, pool_su, pool_s = pool.x, pool.h, pool.su, pool.s

    def chunk(qc, ic):
        qh, qu, qp1 = _forward_trace(params, qc)
        wc = _dist_weights(cx[ic], qc[:, None, :], config)  # [C, 2, K]: per label
        denom = config.query_weight + jnp.sum(wc, axis=2)  # [C, 2]
        a_ctx = wc / denom[..., None]  # [C, 2, K]
        a_q = config.query_weight / denom  # [C, 2]
        g_q = a_q * (qp1[:, None] - jnp.arange(2, dtype=jnp.float32)[None, :])  # [C, 2]
        a_s = a_ctx * pool_s[ic]  # [C, 2, K] = g_i of the context points

        hp = qc[:, None, :]  # h'_0, the same for both labels: [C, 1, D]
        for layer in range(n_layers):
            w, b = params[layer]
            own = g_q * (jnp.sum(hp * qh[layer][:, None, :], -1) + 1.0)  # [C, 2]
            if layer == n_layers - 1:
                # u_L ≡ (−1, 1): the context sum is h'·v + Σ g_i with v = Σ g_i h_{L−1,i}.
                v = _pool_combine(a_s, pool_h[layer], ic, pool_mode)  # [C, 2, d]
                ctx = jnp.sum(hp * v, -1) + jnp.sum(a_s, 2)  # [C, 2]
                corr = (ctx + own)[..., None] * sign[None, None, :]
                hp = _dense(hp, w, b) - lr * corr
            else:
                dots = _pool_dot(hp, pool_h[layer], ic, pool_mode)  # [C, 2, K]
                coef = a_ctx * (dots + 1.0)
                ctx = _pool_combine(coef, pool_su[layer], ic, pool_mode)  # [C, 1 or 2, d]
                corr = ctx + own[..., None] * qu[layer][:, None, :]
                hp = jax.nn.relu(_dense(hp, w, b) - lr * corr)  # [C, 2, d]
        d = hp[..., 1] - hp[..., 0]  # [C, 2] adapted logit differences per label
        # log p_1 of the label-1 model minus log p_0 of the label-0 model.
        return _combine(jax.nn.log_sigmoid(d[:, 1]), jax.nn.log_sigmoid(-d[:, 0]))

    return _chunked_map(chunk, q.shape[0], config.fast_chunk_size, q, idx)


def resolve_impl(config: CNMLConfig) -> tuple[str, str]:
    """(impl, pool_mode) that ``predict`` uses: "auto" → the low-rank path with dense pool
    matmuls, the fastest combination measured on CPU (see experiments/bench_cnml.py; on CPU
    "gather" is ~2-10x and "fused" ~40x slower than "dense", naive ~5-40x slower)."""
    impl = "fast" if config.impl == "auto" else config.impl
    pool = "dense" if config.pool_mode == "auto" else config.pool_mode
    return impl, pool


def predict(params: Params, queries: jnp.ndarray,
            context: Sequence[jnp.ndarray] | PreparedContext, rng: jax.Array | None,
            config: CNMLConfig, context_idx: jnp.ndarray | None = None) -> jnp.ndarray:
    """p_CNML(e=1|q) [Q] for queries [Q, D] (raw, unscaled).

    context: (x [M, D] raw, y [M] int labels) — the finetune pool — or a ``PreparedContext``
    of it for these params. Each query and label uses n_context pool points: ``context_idx``
    [Q, 2, K] (per query and label), [Q, K] (per query), [K] (shared by all queries), or, when
    None, drawn with ``sample_context_indices(rng, …)`` (reference semantics; rng required).
    """
    _check_dim(params, queries, "queries")
    pool = context if isinstance(context, PreparedContext) else None
    if pool is None:
        cx, cy = context
        _check_dim(params, cx, "context x")
        if cy.shape != (cx.shape[0],):
            raise ValueError(f"context y must have shape [{cx.shape[0]}], got {cy.shape}")
        m = cx.shape[0]
    else:
        _check_dim(params, pool.x, "context x")
        m = pool.x.shape[0]
    nq = queries.shape[0]
    if nq < 1:
        raise ValueError(f"need at least one query, got shape {queries.shape}")
    if context_idx is None:
        if rng is None:
            raise ValueError("rng is required when context_idx is None")
        context_idx = sample_context_indices(rng, nq, m, config.n_context)
    elif context_idx.ndim == 1:
        context_idx = jnp.broadcast_to(context_idx, (nq, 2, context_idx.shape[0]))
    elif context_idx.ndim == 2 and context_idx.shape[0] == nq:
        context_idx = jnp.broadcast_to(context_idx[:, None, :], (nq, 2, context_idx.shape[1]))
    if context_idx.ndim != 3 or context_idx.shape[:2] != (nq, 2):
        raise ValueError(f"context_idx must be [K], [{nq}, K] or [{nq}, 2, K], got "
                         f"{context_idx.shape}")
    context_idx = jnp.asarray(context_idx, jnp.int32)
    q = jnp.asarray(queries, jnp.float32) * config.input_scale
    impl, pool_mode = resolve_impl(config)
    if impl == "naive":
        if pool is None:
            cx = jnp.asarray(cx, jnp.float32) * config.input_scale
            cy = jnp.asarray(cy, jnp.int32)
        else:
            cx, cy = pool.x, pool.y
        with _precision(config):
            return _predict_naive(params, q, cx, cy, context_idx, config)
    if pool is None:
        pool = prepare_context(params, context, config)
    with _precision(config):
        return _predict_fast(params, q, pool, context_idx, config, pool_mode)


# --------------------------------------------------------------------------------------------
# curriculum quantities


def eta_ucert(p: jnp.ndarray) -> jnp.ndarray:
    """Eq. 6: 1 − |p(e=0|s) − p(e=1|s)| = 1 − |1 − 2p| for p = p(e=1|s) [...]."""
    return 1.0 - jnp.abs(1.0 - 2.0 * p)


def eta_guidance(p: jnp.ndarray) -> jnp.ndarray:
    """Eq. 7's guidance term: (p − 0.5)·1(p ≥ 0.5) for p = p(e=1|s) [...]."""
    return jnp.where(p >= 0.5, p - 0.5, 0.0)


def curriculum_objective(p: jnp.ndarray, c: float | jnp.ndarray = 4.0,
                         eps: float = 1e-6) -> jnp.ndarray:
    """Eq. 7's per-state term log(η_ucert + c·η_guidance) [...], clipped below at eps."""
    return jnp.log(jnp.maximum(eta_ucert(p) + c * eta_guidance(p), eps))


def soft_cross_entropy(p_candidates: jnp.ndarray, p_goals: jnp.ndarray,
                       eps: float = 1e-6) -> jnp.ndarray:
    """Eq. 11's CE term [K, N]: CE(p(s_n); y = p(g+_k)) = −y log p − (1 − y) log(1 − p).

    p_candidates [N] = p_CNML(e=1|s), p_goals [K] = p_CNML(e=1|g+); p is clipped to
    [eps, 1 − eps] and y to [0, 1], so that an exact 0/1 causes no NaN.
    """
    if p_candidates.ndim != 1:
        raise ValueError(f"p_candidates must be [N], got {p_candidates.shape}")
    if p_goals.ndim != 1:
        raise ValueError(f"p_goals must be [K], got {p_goals.shape}")
    p = jnp.clip(p_candidates, eps, 1.0 - eps)[None, :]
    y = jnp.clip(p_goals, 0.0, 1.0)[:, None]
    return -(y * jnp.log(p) + (1.0 - y) * jnp.log1p(-p))


def curriculum_cost(p_candidates: jnp.ndarray, p_goals: jnp.ndarray, f_candidates: jnp.ndarray,
                    L: float | jnp.ndarray, eps: float = 1e-6) -> jnp.ndarray:
    """Eq. 11 cost matrix w [K, N]: w[k, n] = CE(p(s_n); y = p(g+_k)) − L·f(s_n).

    p_candidates [N] = p_CNML(e=1|s), p_goals [K] = p_CNML(e=1|g+), f_candidates [N] = f_φ(s);
    CE as in soft_cross_entropy.
    """
    if f_candidates.shape != p_candidates.shape:
        raise ValueError(f"p_candidates and f_candidates must be [N], got {p_candidates.shape} "
                         f"and {f_candidates.shape}")
    return soft_cross_entropy(p_candidates, p_goals, eps) - L * f_candidates[None, :]
