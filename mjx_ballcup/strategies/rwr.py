"""Reward-weighted regression, RWR (Peters & Schaal 2007, *Reinforcement learning by reward-weighted regression
for operational space control*), in the episodic parameter-space form that Kober & Peters (2009) compared with
PoWER: an EM step that refits the search distribution to the samples weighted by a transformed return,

    u_i = exp(beta * R_i) / sum_j exp(beta * R_j)        (R the return, in [0, 1] on this task; beta > 0)
    m' = sum_i u_i theta_i,     s'^2 = sum_i u_i (theta_i - m')^2   (with ``adapt_std``, floored at floor x s0)

Unlike PoWER it draws no history (no importance sampling) and transforms the returns exponentially, so beta sets
how greedy the step is: beta -> 0 averages the samples, beta -> inf takes the best. Returns far below 1 (a
problem whose returns underflow, exp(-100)) carry no signal through exp(beta R); ``utility = "rank"`` replaces R by
the sample's centered rank in [-0.5, 0.5]. In the normalised coordinates
of :mod:`mjx_ballcup.strategies._common`.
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
    name: ClassVar[str] = "rwr"
    sigma: tuple[float, ...] = (1.0, 0.0, 0.0)  # initial std per parameter group (w, kappa, delta); 0 freezes
    beta: float = 20.0  # the exponential transformation's inverse temperature on R in [0, 1]
    utility: str = "return"  # "return" (R) or "rank" (centered ranks)
    adapt_std: bool = False  # refit the std too (the weighted EM step), not only the mean
    std_floor: float = 0.05  # with adapt_std, the std never falls below this x the initial std

    def __post_init__(self):
        _common.check_sigma("rwr", self.sigma)
        if not (self.beta > 0 and math.isfinite(self.beta)) or not 0 <= self.std_floor <= 1:
            raise ValueError(f"rwr: need beta > 0 and 0 <= std_floor <= 1, got {self.beta}, {self.std_floor}")
        if self.utility not in _common.UTILITIES:
            raise ValueError(f"rwr: utility must be one of {', '.join(_common.UTILITIES)}, got {self.utility!r}")


class RWRParams(NamedTuple):
    sigma: jax.Array  # (G,)
    beta: jax.Array  # ()
    std_floor: jax.Array  # ()


class RWRState(NamedTuple):
    theta0: jax.Array
    scale: jax.Array
    mean: jax.Array  # (n,) normalised
    std: jax.Array  # (n,) normalised
    best_fitness: jax.Array
    best_theta: jax.Array
    iteration: jax.Array


class RWRMetrics(NamedTuple):
    best_fitness: jax.Array
    mean_std: jax.Array
    weight_ess: jax.Array  # () 1 / sum u^2


def make(config: Config, num_dims: int, num_samples: int, *, group=None, log_basis=None) -> Strategy:
    del log_basis
    group = _common.groups("rwr", num_dims, group)
    coords = _common.Coordinates(_common.active_index("rwr", config.sigma, group, num_dims), group)
    n = coords.n

    def default_params() -> RWRParams:
        return RWRParams(sigma=jnp.asarray(config.sigma, jnp.float32), beta=jnp.float32(config.beta),
                         std_floor=jnp.float32(config.std_floor))

    def init_fn(key, theta0, params: RWRParams) -> RWRState:
        del key
        theta0 = _common.start("rwr", theta0, num_dims)
        return RWRState(theta0=theta0, scale=coords.scale(params.sigma), mean=jnp.zeros((n,), jnp.float32),
                        std=jnp.ones((n,), jnp.float32), best_fitness=jnp.float32(-jnp.inf), best_theta=theta0,
                        iteration=jnp.zeros((), jnp.int32))

    def ask_fn(key, state: RWRState, params):
        z = jax.random.normal(key, (num_samples, n), jnp.float32)
        return coords.to_theta(state.theta0, state.scale, state.mean + state.std * z), state

    def tell_fn(state: RWRState, samples, evaluation: Evaluation, params: RWRParams):
        f = _common.fitness(evaluation.log_ret)
        u = jax.nn.softmax(params.beta * _common.utility(evaluation.log_ret, config.utility))
        x = coords.to_x(state.theta0, state.scale, samples)
        mean = u @ x
        std = jnp.maximum(jnp.sqrt(u @ (x - mean) ** 2), params.std_floor) if config.adapt_std else state.std
        bf, bt = _common.best(f, samples, state.best_fitness, state.best_theta)
        new = RWRState(theta0=state.theta0, scale=state.scale, mean=mean, std=std, best_fitness=bf, best_theta=bt,
                       iteration=state.iteration + 1)
        return new, RWRMetrics(best_fitness=new.best_fitness, mean_std=jnp.mean(std), weight_ess=1.0 / jnp.sum(u**2))

    return Strategy(name=Config.name, num_dims=num_dims, num_samples=num_samples, default_params=default_params,
                    init=init_fn, ask=ask_fn, tell=tell_fn,
                    mean=lambda state: coords.to_theta(state.theta0, state.scale, state.mean),
                    metrics_fields=RWRMetrics._fields)


Params = RWRParams  # the traced numbers (a sweep over them is a vmap, and reuses the compiled program)
