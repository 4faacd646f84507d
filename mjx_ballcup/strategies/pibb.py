"""PI-BB: black-box policy improvement with path integrals (Stulp & Sigaud 2012, *Path integral policy improvement
with covariance matrix adaptation*; 2013, *Robot skill learning: from reinforcement learning to evolution
strategies*), the episodic, black-box form of PI^2 with its cost-weighted averaging and covariance update.

    theta_i ~ N(m, diag(s^2)),   J_i = -log R_i (the cost: the task's return is R = exp(-J))
    P_i = exp(-h (J_i - min J) / (max J - min J)) / sum_j (...)            (eliteness h, 10 in the papers)
    m' = sum_i P_i theta_i,      s'^2 = (1 - lr) s^2 + lr * sum_i P_i (theta_i - m)^2,   s' >= floor * s0

The covariance is the probability-weighted spread around the *old* mean (PI^2-CMA's update; "covariance matrix
adaptation" here with a diagonal covariance, as the 198 coupling gains and at most a few hundred samples per
iteration do not determine a full one), smoothed with the rate lr and bounded below by floor x the initial std,
the lower bound PI-BB uses against premature convergence. A rollout with zero return (J = inf) gets weight 0.
Everything is in the normalised coordinates of :mod:`mjx_ballcup.strategies._common`.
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
    name: ClassVar[str] = "pibb"
    sigma: tuple[float, ...] = (1.0, 0.0, 0.0)  # initial std per parameter group (w, kappa, delta); 0 freezes
    eliteness: float = 10.0  # h
    cov_rate: float = 1.0  # lr of the covariance update (1: replace it; 0: keep the initial std)
    std_floor: float = 0.05  # the std never falls below this x the initial std

    def __post_init__(self):
        _common.check_sigma("pibb", self.sigma)
        if not (self.eliteness > 0 and math.isfinite(self.eliteness)) or not 0 <= self.cov_rate <= 1 \
                or not 0 <= self.std_floor <= 1:
            raise ValueError(f"pibb: need eliteness > 0, 0 <= cov_rate <= 1, 0 <= std_floor <= 1, got {self}")


class PIBBParams(NamedTuple):
    sigma: jax.Array  # (G,)
    eliteness: jax.Array  # ()
    cov_rate: jax.Array  # ()
    std_floor: jax.Array  # ()


class PIBBState(NamedTuple):
    theta0: jax.Array
    scale: jax.Array
    mean: jax.Array  # (n,) normalised
    std: jax.Array  # (n,) normalised (1 at the start)
    best_fitness: jax.Array
    best_theta: jax.Array
    iteration: jax.Array


class PIBBMetrics(NamedTuple):
    best_fitness: jax.Array
    mean_std: jax.Array
    weight_ess: jax.Array  # () effective number of samples of the weights, 1 / sum P^2


def probabilities(f: jax.Array, h) -> jax.Array:
    """PI-BB's weights of the S samples from their fitness f = -J (higher is better); -inf gets 0."""
    finite = jnp.isfinite(f)
    hi = jnp.max(jnp.where(finite, f, -jnp.inf))
    lo = jnp.min(jnp.where(finite, f, jnp.inf))
    span = jnp.where(hi > lo, hi - lo, 1.0)
    logits = jnp.where(finite, -h * (hi - f) / span, -jnp.inf)  # J - min J = max f - f
    return jax.nn.softmax(logits)


def make(config: Config, num_dims: int, num_samples: int, *, group=None, log_basis=None) -> Strategy:
    del log_basis
    if num_samples < 2:
        raise ValueError(f"pibb needs at least 2 samples per iteration, got {num_samples}")
    group = _common.groups("pibb", num_dims, group)
    coords = _common.Coordinates(_common.active_index("pibb", config.sigma, group, num_dims), group)
    n = coords.n

    def default_params() -> PIBBParams:
        return PIBBParams(sigma=jnp.asarray(config.sigma, jnp.float32), eliteness=jnp.float32(config.eliteness),
                          cov_rate=jnp.float32(config.cov_rate), std_floor=jnp.float32(config.std_floor))

    def init_fn(key, theta0, params: PIBBParams) -> PIBBState:
        del key
        theta0 = _common.start("pibb", theta0, num_dims)
        return PIBBState(theta0=theta0, scale=coords.scale(params.sigma), mean=jnp.zeros((n,), jnp.float32),
                         std=jnp.ones((n,), jnp.float32), best_fitness=jnp.float32(-jnp.inf), best_theta=theta0,
                         iteration=jnp.zeros((), jnp.int32))

    def ask_fn(key, state: PIBBState, params):
        z = jax.random.normal(key, (num_samples, n), jnp.float32)
        return coords.to_theta(state.theta0, state.scale, state.mean + state.std * z), state

    def tell_fn(state: PIBBState, samples, evaluation: Evaluation, params: PIBBParams):
        f = _common.fitness(evaluation.log_ret)
        p = probabilities(f, params.eliteness)
        x = coords.to_x(state.theta0, state.scale, samples)
        mean = p @ x
        spread = p @ (x - state.mean) ** 2
        var = (1 - params.cov_rate) * state.std**2 + params.cov_rate * spread
        std = jnp.maximum(jnp.sqrt(var), params.std_floor)
        bf, bt = _common.best(f, samples, state.best_fitness, state.best_theta)
        none = ~jnp.any(jnp.isfinite(f))  # every return zero: nothing to weight, stay
        new = PIBBState(theta0=state.theta0, scale=state.scale, mean=jnp.where(none, state.mean, mean),
                        std=jnp.where(none, state.std, std), best_fitness=bf, best_theta=bt,
                        iteration=state.iteration + 1)
        return new, PIBBMetrics(best_fitness=new.best_fitness, mean_std=jnp.mean(new.std),
                                weight_ess=1.0 / jnp.sum(p**2))

    return Strategy(name=Config.name, num_dims=num_dims, num_samples=num_samples, default_params=default_params,
                    init=init_fn, ask=ask_fn, tell=tell_fn,
                    mean=lambda state: coords.to_theta(state.theta0, state.scale, state.mean),
                    metrics_fields=PIBBMetrics._fields)


Params = PIBBParams  # the traced numbers (a sweep over them is a vmap, and reuses the compiled program)
