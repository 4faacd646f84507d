"""The cross-entropy method (Rubinstein 1999; de Boer et al. 2005) with a diagonal Gaussian.

    theta_i ~ N(mu, diag(s^2)),   elite = the best ceil(rho S) of the S samples by fitness,
    mu' = (1 - a) mu + a mean(elite),   s' = (1 - a) s + a (std(elite) + s_add)

Fitness is "higher is better" (``Evaluation.log_ret``: the log-return on the task, or any score). With
smoothing a = 1 and additive noise s_add (which keeps the search from collapsing onto one point) this is
the search the teacher demonstration uses (:mod:`mjx_ballcup.demonstration`). The initial std is given
per parameter group (as PoWER's sigma), so a sweep over it is a vmap.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup.types import Evaluation, Strategy


@dataclasses.dataclass(frozen=True)
class Config:
    """The cross-entropy method's settings (every default defined here once)."""

    name: ClassVar[str] = "cem"
    sigma: tuple[float, ...] = (1.0, 0.0, 0.0)  # initial std per parameter group (w, kappa, delta); 0 freezes
    elite_fraction: float = 0.1  # rho
    smoothing: float = 1.0  # a: 1 replaces mean and std by the elite's
    std_add: float = 0.0  # s_add, added to the elite std in units of the initial std (keeps exploring)

    def __post_init__(self):
        if any(not (v >= 0 and np.isfinite(v)) for v in self.sigma):
            raise ValueError(f"cem: every sigma must be a finite number >= 0, got {self.sigma}")
        if not 0 < self.elite_fraction <= 1 or not 0 < self.smoothing <= 1 or not self.std_add >= 0:
            raise ValueError(f"cem: need 0 < elite_fraction <= 1, 0 < smoothing <= 1, std_add >= 0, got {self}")


class CEMParams(NamedTuple):
    sigma: jax.Array  # (G,) initial std per group
    smoothing: jax.Array  # ()
    std_add: jax.Array  # () in units of the initial std


class CEMState(NamedTuple):
    mean: jax.Array  # (D,)
    std: jax.Array  # (D,)
    best_fitness: jax.Array  # () best fitness seen
    best_theta: jax.Array  # (D,) the sample that had it
    iteration: jax.Array  # () int32


class CEMMetrics(NamedTuple):
    elite_fitness: jax.Array  # () mean fitness of this iteration's elite
    best_fitness: jax.Array  # () best fitness seen so far
    mean_std: jax.Array  # () mean std after the update


def num_elite(config: Config, num_samples: int) -> int:
    return max(1, math.ceil(config.elite_fraction * num_samples - 1e-9))


def make(config: Config, num_dims: int, num_samples: int, *, group=None, log_basis=None) -> Strategy:
    """The cross-entropy method behind :class:`mjx_ballcup.types.Strategy` (``log_basis`` is not used)."""
    del log_basis
    group = jnp.zeros((num_dims,), jnp.int32) if group is None else jnp.asarray(group)
    if group.shape != (num_dims,):
        raise ValueError(f"cem: group must have shape ({num_dims},), got {group.shape}")
    k = num_elite(config, num_samples)

    def default_params() -> CEMParams:
        return CEMParams(sigma=jnp.asarray(config.sigma, jnp.float32), smoothing=jnp.float32(config.smoothing),
                         std_add=jnp.float32(config.std_add))

    def init_fn(key, theta0, params: CEMParams) -> CEMState:
        del key
        theta0 = jnp.asarray(theta0, jnp.float32)
        if theta0.shape != (num_dims,):
            raise ValueError(f"cem: initial theta must have shape ({num_dims},), got {theta0.shape}")
        std = jnp.asarray(params.sigma, jnp.float32)[group]
        return CEMState(mean=theta0, std=std, best_fitness=jnp.float32(-jnp.inf), best_theta=theta0,
                        iteration=jnp.zeros((), jnp.int32))

    def ask_fn(key, state: CEMState, params):
        eps = jax.random.normal(key, (num_samples, num_dims), state.mean.dtype)
        return state.mean + state.std * eps, state

    def tell_fn(state: CEMState, samples, evaluation: Evaluation, params: CEMParams):
        fit = jnp.where(jnp.isnan(evaluation.log_ret), -jnp.inf, evaluation.log_ret)
        top, idx = jax.lax.top_k(fit, k)
        elite = samples[idx]
        a = params.smoothing
        sigma0 = jnp.asarray(params.sigma, jnp.float32)[group]
        mean = (1 - a) * state.mean + a * elite.mean(0)
        std = (1 - a) * state.std + a * (elite.std(0) + params.std_add * sigma0)
        std = jnp.where(sigma0 > 0, std, 0.0)  # a frozen group stays frozen
        mean = jnp.where(sigma0 > 0, mean, state.mean)
        better = top[0] > state.best_fitness
        new = CEMState(mean=mean, std=std, best_fitness=jnp.where(better, top[0], state.best_fitness),
                       best_theta=jnp.where(better, elite[0], state.best_theta), iteration=state.iteration + 1)
        finite_top = jnp.where(jnp.isfinite(top), top, jnp.nan)
        return new, CEMMetrics(elite_fitness=jnp.nanmean(finite_top), best_fitness=new.best_fitness,
                               mean_std=jnp.mean(std))

    return Strategy(name=Config.name, num_dims=num_dims, num_samples=num_samples, default_params=default_params,
                    init=init_fn, ask=ask_fn, tell=tell_fn, mean=lambda state: state.mean,
                    metrics_fields=CEMMetrics._fields)


Params = CEMParams  # the traced numbers (a sweep over them is a vmap, and reuses the compiled program)
