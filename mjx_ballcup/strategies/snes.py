"""Separable natural evolution strategies, SNES (Schaul, Glasmachers & Schmidhuber 2011), the diagonal member of
the NES family (xNES with a diagonal covariance): it scales to the 198 coupling gains where xNES's full covariance
would need far more samples per iteration.

    x_i = mu + s * z_i,  z_i ~ N(0, I),          u_i = max(0, log(S/2 + 1) - log(rank_i)) / sum_j (...) - 1/S
    mu' = mu + eta_mu s * sum_i u_i z_i,          s' = s * exp(eta_s / 2 * sum_i u_i (z_i^2 - 1))

rank_i = 1 for the best sample; eta_mu = 1 and eta_s = (3 + log n) / (5 sqrt n) by default (the paper's), both in the
traced params so a sweep over them is a vmap. It runs in the normalised coordinates of
:mod:`mjx_ballcup.strategies._common`, starting at mu = 0, s = 1 (the configured sigma per group).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from mjx_ballcup.strategies import _common
from mjx_ballcup.types import Evaluation, Strategy


@dataclasses.dataclass(frozen=True)
class Config:
    name: ClassVar[str] = "snes"
    sigma: tuple[float, ...] = (1.0, 0.0, 0.0)  # initial std per parameter group (w, kappa, delta); 0 freezes
    lr_mean: float = 1.0  # eta_mu
    lr_std: float = 0.0  # eta_s; 0: the paper's (3 + log n) / (5 sqrt n) for the searched dimension n

    def __post_init__(self):
        _common.check_sigma("snes", self.sigma)
        ok_mean = self.lr_mean > 0 and math.isfinite(self.lr_mean)
        if not ok_mean or not (self.lr_std >= 0 and math.isfinite(self.lr_std)):
            raise ValueError(f"snes: need lr_mean > 0 and lr_std >= 0, got {self.lr_mean}, {self.lr_std}")


class SNESParams(NamedTuple):
    sigma: jax.Array  # (G,)
    lr_mean: jax.Array  # ()
    lr_std: jax.Array  # ()


class SNESState(NamedTuple):
    theta0: jax.Array  # (D,)
    scale: jax.Array  # (n,)
    mean: jax.Array  # (n,) normalised
    std: jax.Array  # (n,) s, normalised
    best_fitness: jax.Array
    best_theta: jax.Array
    iteration: jax.Array


class SNESMetrics(NamedTuple):
    best_fitness: jax.Array
    mean_std: jax.Array  # () mean of s (1 at the start)


def utilities(f: jax.Array) -> jax.Array:
    """NES fitness shaping: log-rank utilities of the S samples minus 1/S (they sum to 0)."""
    s = f.shape[0]
    raw = jnp.maximum(0.0, math.log(s / 2 + 1) - jnp.log(_common.ranks(f).astype(jnp.float32) + 1))
    return raw / jnp.sum(raw) - 1.0 / s


def make(config: Config, num_dims: int, num_samples: int, *, group=None, log_basis=None) -> Strategy:
    del log_basis
    if num_samples < 2:
        raise ValueError(f"snes needs at least 2 samples per iteration (it ranks them), got {num_samples}")
    group = _common.groups("snes", num_dims, group)
    coords = _common.Coordinates(_common.active_index("snes", config.sigma, group, num_dims), group)
    n = coords.n
    lr_std = config.lr_std or (3 + math.log(n)) / (5 * math.sqrt(n))

    def default_params() -> SNESParams:
        return SNESParams(sigma=jnp.asarray(config.sigma, jnp.float32), lr_mean=jnp.float32(config.lr_mean),
                          lr_std=jnp.float32(lr_std))

    def init_fn(key, theta0, params: SNESParams) -> SNESState:
        del key
        theta0 = _common.start("snes", theta0, num_dims)
        return SNESState(theta0=theta0, scale=coords.scale(params.sigma), mean=jnp.zeros((n,), jnp.float32),
                         std=jnp.ones((n,), jnp.float32), best_fitness=jnp.float32(-jnp.inf), best_theta=theta0,
                         iteration=jnp.zeros((), jnp.int32))

    def ask_fn(key, state: SNESState, params):
        z = jax.random.normal(key, (num_samples, n), jnp.float32)
        return coords.to_theta(state.theta0, state.scale, state.mean + state.std * z), state

    def tell_fn(state: SNESState, samples, evaluation: Evaluation, params: SNESParams):
        f = _common.fitness(evaluation.log_ret)
        z = (coords.to_x(state.theta0, state.scale, samples) - state.mean) / state.std
        u = utilities(f)
        mean = state.mean + params.lr_mean * state.std * (u @ z)
        std = state.std * jnp.exp(0.5 * params.lr_std * (u @ (z**2 - 1)))
        bf, bt = _common.best(f, samples, state.best_fitness, state.best_theta)
        new = SNESState(theta0=state.theta0, scale=state.scale, mean=mean, std=std, best_fitness=bf, best_theta=bt,
                        iteration=state.iteration + 1)
        return new, SNESMetrics(best_fitness=new.best_fitness, mean_std=jnp.mean(std))

    return Strategy(name=Config.name, num_dims=num_dims, num_samples=num_samples, default_params=default_params,
                    init=init_fn, ask=ask_fn, tell=tell_fn,
                    mean=lambda state: coords.to_theta(state.theta0, state.scale, state.mean),
                    metrics_fields=SNESMetrics._fields)


Params = SNESParams  # the traced numbers (a sweep over them is a vmap, and reuses the compiled program)
