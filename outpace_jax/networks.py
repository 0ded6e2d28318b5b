"""Small flax MLP shared by SAC (actor, critics) and the potential f_φ (SPEC §2).

Every layer is orthogonally initialised with gain 1 and zero bias, as in the reference
implementation (its `weight_init` on every `nn.Linear`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax.numpy as jnp

__all__ = ["MLP", "ACTIVATIONS", "get_activation"]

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


class MLP(nn.Module):
    """x: [..., D] -> [..., out]; `len(hidden)` hidden layers with `activation` between them.

    hidden: hidden widths, e.g. (512, 512, 512).
    out: output width.
    activation: a name from ACTIVATIONS or a callable.
    gain: orthogonal-init gain of every layer (reference: 1.0).
    """

    hidden: Sequence[int]
    out: int
    activation: str | Callable = "relu"
    gain: float = 1.0

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        act = get_activation(self.activation)
        init = nn.initializers.orthogonal(self.gain)
        for i, width in enumerate(self.hidden):
            x = nn.Dense(width, kernel_init=init, bias_init=nn.initializers.zeros,
                         name=f"Dense_{i}")(x)
            x = act(x)
        return nn.Dense(self.out, kernel_init=init, bias_init=nn.initializers.zeros,
                        name=f"Dense_{len(self.hidden)}")(x)
