"""Episodic natural actor-critic, eNAC (Peters & Schaal 2008, *Natural actor-critic*; its episodic form as in
*Reinforcement learning of motor skills with policy gradients*), in parameter space, its steps made by optax.

The natural gradient w and a constant J come from regressing the samples' utilities on their score functions:

    [psi_i^T, 1] [w; J] = u_i,   psi_i = grad_m log N(theta_i; m, diag(s0^2))    (z_i in normalised coordinates)

solved in the least-squares sense, with an optional ridge on w (not on J): with fewer samples than parameters
(198 gains, tens of samples) the unregularised system is underdetermined and least squares returns its
minimum-norm solution. The mean moves by ``learning_rate`` x optax's direction of w. u is the return or its rank.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from mjx_ballcup.strategies import _gradient


@dataclasses.dataclass(frozen=True)
class Config:
    name: ClassVar[str] = "enac"
    sigma: tuple[float, ...] = (1.0, 0.0, 0.0)  # exploration std per parameter group (w, kappa, delta); 0 freezes
    learning_rate: float = 1.0
    utility: str = "return"  # "return" or "rank"
    optimizer: str = "sgd"  # "sgd" or "adam"
    ridge: float = 0.0  # lambda on |w|^2 in the regression, in units of the samples' count

    def __post_init__(self):
        _gradient.check("enac", self)
        if not (self.ridge >= 0 and math.isfinite(self.ridge)):
            raise ValueError(f"enac: ridge must be a finite number >= 0, got {self.ridge}")


class ENACParams(NamedTuple):
    sigma: jax.Array  # (G,)
    learning_rate: jax.Array  # ()
    ridge: jax.Array  # ()


def natural_gradient(z: jax.Array, u: jax.Array, ridge) -> jax.Array:
    """w of the least-squares fit u ~ z w + J, ridge * S * |w|^2 added (J free)."""
    s, n = z.shape
    phi = jnp.concatenate([z, jnp.ones((s, 1), z.dtype)], axis=1)
    reg = jnp.sqrt(ridge * s) * jnp.eye(n, n + 1, dtype=z.dtype)
    a = jnp.concatenate([phi, reg])
    b = jnp.concatenate([u, jnp.zeros((n,), u.dtype)])
    sol = jnp.linalg.lstsq(a, b)[0]
    return sol[:n]


def make(config: Config, num_dims: int, num_samples: int, *, group=None, log_basis=None):
    del log_basis
    return _gradient.make("enac", config, ENACParams, lambda z, u, p: natural_gradient(z, u, p.ridge),
                          num_dims, num_samples, group)


Params = ENACParams  # the traced numbers (a sweep over them is a vmap, and reuses the compiled program)
