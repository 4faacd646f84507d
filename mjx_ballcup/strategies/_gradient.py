"""Shared body of the two policy-gradient strategies (episodic REINFORCE and eNAC): a Gaussian search distribution
N(m, diag(s0^2)) over the parameters with a fixed std, the mean moved by optax along a gradient estimated from the
batch. In the normalised coordinates of :mod:`mjx_ballcup.strategies._common` the samples are x_i = m + z_i,
z_i ~ N(0, I), and the likelihood ratio's score is grad_m log N(x_i; m, I) = z_i, with Fisher information I.
Each strategy supplies ``estimate(z (S, n), u (S,), params) -> ascent direction (n,)``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mjx_ballcup.strategies import _common
from mjx_ballcup.types import Evaluation, Strategy


def check(name: str, config) -> None:
    _common.check_sigma(name, config.sigma)
    if not (config.learning_rate > 0 and math.isfinite(config.learning_rate)):
        raise ValueError(f"{name}: learning_rate must be a finite number > 0, got {config.learning_rate}")
    if config.utility not in _common.UTILITIES:
        raise ValueError(f"{name}: utility must be one of {', '.join(_common.UTILITIES)}, got {config.utility!r}")
    if config.optimizer not in _common.OPTIMIZERS:
        raise ValueError(f"{name}: optimizer must be one of {', '.join(_common.OPTIMIZERS)}, got {config.optimizer!r}")


class GradientState(NamedTuple):
    theta0: jax.Array
    scale: jax.Array
    mean: jax.Array  # (n,) normalised
    opt_state: Any  # optax state of the direction transformation
    best_fitness: jax.Array
    best_theta: jax.Array
    iteration: jax.Array


class GradientMetrics(NamedTuple):
    best_fitness: jax.Array
    step_norm: jax.Array  # () |mean' - mean| in units of the initial std
    gradient_norm: jax.Array  # () |the ascent direction before optax|


def make(name: str, config, params_type, estimate, num_dims: int, num_samples: int, group) -> Strategy:
    if num_samples < 2:
        raise ValueError(f"{name} needs at least 2 samples per iteration (a gradient from one is its own baseline)")
    group = _common.groups(name, num_dims, group)
    coords = _common.Coordinates(_common.active_index(name, config.sigma, group, num_dims), group)
    n = coords.n
    opt = _common.direction(config.optimizer)

    def default_params():
        extra = {f: jnp.float32(getattr(config, f)) for f in params_type._fields if f != "sigma"}
        return params_type(sigma=jnp.asarray(config.sigma, jnp.float32), **extra)

    def init_fn(key, theta0, params):
        del key
        theta0 = _common.start(name, theta0, num_dims)
        mean = jnp.zeros((n,), jnp.float32)
        return GradientState(theta0=theta0, scale=coords.scale(params.sigma), mean=mean, opt_state=opt.init(mean),
                             best_fitness=jnp.float32(-jnp.inf), best_theta=theta0, iteration=jnp.zeros((), jnp.int32))

    def ask_fn(key, state: GradientState, params):
        z = jax.random.normal(key, (num_samples, n), jnp.float32)
        return coords.to_theta(state.theta0, state.scale, state.mean + z), state

    def tell_fn(state: GradientState, samples, evaluation: Evaluation, params):
        f = _common.fitness(evaluation.log_ret)
        z = coords.to_x(state.theta0, state.scale, samples) - state.mean
        g = estimate(z, _common.utility(evaluation.log_ret, config.utility), params)
        d, opt_state = opt.update(g, state.opt_state)
        step = params.learning_rate * d
        bf, bt = _common.best(f, samples, state.best_fitness, state.best_theta)
        new = GradientState(theta0=state.theta0, scale=state.scale, mean=state.mean + step, opt_state=opt_state,
                            best_fitness=bf, best_theta=bt, iteration=state.iteration + 1)
        return new, GradientMetrics(best_fitness=new.best_fitness, step_norm=jnp.linalg.norm(step),
                                    gradient_norm=jnp.linalg.norm(g))

    return Strategy(name=name, num_dims=num_dims, num_samples=num_samples, default_params=default_params,
                    init=init_fn, ask=ask_fn, tell=tell_fn,
                    mean=lambda state: coords.to_theta(state.theta0, state.scale, state.mean),
                    metrics_fields=GradientMetrics._fields)
