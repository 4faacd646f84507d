"""Episodic REINFORCE with a baseline (Williams 1992), in parameter space (as Kober & Peters 2009 compared it with
PoWER; Sehnke et al.'s PGPE without its std adaptation), its steps made by optax:

    theta_i = m + eps_i,  eps_i ~ N(0, diag(s0^2));      g_j = 1/S sum_i (u_i - b_j) eps_ij / s0_j^2
    b_j = sum_i eps_ij^2 u_i / sum_i eps_ij^2   (the variance-minimising baseline per parameter, Peters & Schaal 2008)

u_i is the sample's return R_i (``utility = "return"``, the literature's choice) or its centered rank
(``"rank"``); ``baseline = "mean"`` uses b = mean(u) instead. In the normalised coordinates eps / s0^2 is z_i (a
step of 1 is one initial std), and the mean moves by ``learning_rate`` x optax's direction (``sgd`` or ``adam``).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from mjx_ballcup.strategies import _gradient


@dataclasses.dataclass(frozen=True)
class Config:
    name: ClassVar[str] = "reinforce"
    sigma: tuple[float, ...] = (1.0, 0.0, 0.0)  # exploration std per parameter group (w, kappa, delta); 0 freezes
    learning_rate: float = 1.0  # in initial stds per unit of gradient (sgd) or per step (adam)
    utility: str = "return"  # "return" or "rank"
    optimizer: str = "sgd"  # "sgd" or "adam"
    baseline: str = "optimal"  # "optimal" (per parameter) or "mean"

    def __post_init__(self):
        _gradient.check("reinforce", self)
        if self.baseline not in ("optimal", "mean"):
            raise ValueError(f"reinforce: baseline must be 'optimal' or 'mean', got {self.baseline!r}")


class ReinforceParams(NamedTuple):
    sigma: jax.Array  # (G,)
    learning_rate: jax.Array  # ()


def gradient(z: jax.Array, u: jax.Array, baseline: str) -> jax.Array:
    """The likelihood-ratio gradient of E[u] w.r.t. the normalised mean, with the chosen baseline."""
    if baseline == "optimal":
        z2 = z**2
        b = (z2 * u[:, None]).sum(0) / jnp.maximum(z2.sum(0), 1e-12)
    else:
        b = jnp.mean(u)
    return jnp.mean((u[:, None] - b) * z, axis=0)


def make(config: Config, num_dims: int, num_samples: int, *, group=None, log_basis=None):
    del log_basis
    return _gradient.make("reinforce", config, ReinforceParams, lambda z, u, p: gradient(z, u, config.baseline),
                          num_dims, num_samples, group)


Params = ReinforceParams  # the traced numbers (a sweep over them is a vmap, and reuses the compiled program)
