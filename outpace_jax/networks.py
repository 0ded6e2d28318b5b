"""Small flax MLP shared by SAC (actor, critics) and the potential f_φ (REFERENCE §2).

Every layer is orthogonally initialised with gain 1 and zero bias, as in the reference
implementation (its `weight_init` on every `nn.Linear`).

The orthogonal matrices come from Gram–Schmidt in plain jnp (`orthogonal`), not from LAPACK's QR
(flax's `initializers.orthogonal`): jaxlib 0.10.2's CPU LAPACK kernels split a batched QR over
XLA's intra-op thread pool and block their pool thread until the pieces finish, so a few such
QRs at once (the twin critics, the f_φ ensemble, or init vmapped over sweep members) deadlock a
2-core CPU at 0% CPU with no error.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = ["MLP", "ACTIVATIONS", "get_activation", "orthogonal"]

ACTIVATIONS: dict[str, Callable[[jnp.ndarray], jnp.ndarray]] = {
    "relu": nn.relu,
    "tanh": jnp.tanh,
    "elu": nn.elu,
    "gelu": nn.gelu,
    "silu": nn.silu,
}


def get_activation(name: str | Callable) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """Activation by name ('relu', 'tanh', …) or pass a callable through."""
    if callable(name):
        return name
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; expected one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def orthogonal(gain: float = 1.0) -> Callable:
    """Initializer with flax's `initializers.orthogonal` contract for 2-D kernels [in, out]:
    gain · Q, where Q has orthonormal columns (in ≥ out) or rows (in < out) and is the Q of the
    QR factorisation with positive diagonal of a standard normal matrix — the same Q that flax
    computes with LAPACK, here by Gram–Schmidt with one re-orthogonalisation pass (CGS2, accurate
    to float32 rounding), so it needs no LAPACK call (see the module docstring)."""

    def init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
        if len(shape) != 2:
            raise ValueError(f"orthogonal init expects a 2-D kernel shape, got {tuple(shape)}")
        n_in, n_out = shape
        tall = (max(n_in, n_out), min(n_in, n_out))
        a = jax.random.normal(key, tall, jnp.float32)

        def column(q, j_col):
            j, v = j_col
            for _ in range(2):  # the second pass restores orthogonality lost to rounding
                v = v - q @ (q.T @ v)
            return q.at[:, j].set(v / jnp.linalg.norm(v)), None

        q, _ = jax.lax.scan(column, jnp.zeros(tall, jnp.float32),
                            (jnp.arange(tall[1]), a.T))
        q = q if n_in >= n_out else q.T
        return (gain * q).astype(dtype)

    return init


class MLP(nn.Module):
    """x: [..., D] -> [..., out]; `len(hidden)` hidden layers with `activation` between them.

    hidden: hidden widths, e.g. (512, 512, 512).
    out: output width.
    activation: a name from ACTIVATIONS or a callable.
    gain: orthogonal-init gain of every layer (reference: 1.0).
    layer_norm: LayerNorm (learned scale and offset, ε 1e-5) on each hidden layer's
    pre-activation (not in the reference; a remedy for critics that bootstrap on their own
    overestimates, as each hidden layer's scale is fixed whatever the inputs).
    dtype: matmul/activation dtype (None: float32). Parameters stay float32 and the output is
    float32 either way; bfloat16 trades precision for matmul throughput on accelerators.
    """

    hidden: Sequence[int]
    out: int
    activation: str | Callable = "relu"
    gain: float = 1.0
    dtype: jnp.dtype | None = None
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        act = get_activation(self.activation)
        init = orthogonal(self.gain)
        for i, width in enumerate(self.hidden):
            x = nn.Dense(width, kernel_init=init, bias_init=nn.initializers.zeros,
                         dtype=self.dtype, name=f"Dense_{i}")(x)
            if self.layer_norm:
                x = nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, name=f"LayerNorm_{i}")(x)
            x = act(x)
        out = nn.Dense(self.out, kernel_init=init, bias_init=nn.initializers.zeros,
                       dtype=self.dtype, name=f"Dense_{len(self.hidden)}")(x)
        return out.astype(jnp.float32)
