"""What several strategies share: the searched coordinates, fitness cleaning, rank utilities, the group check.

**Searched coordinates.** The parameters of the coupled primitive live on very different scales (forcing weights
w, coupling gains kappa and delta), so every strategy here searches in normalised coordinates

    x_j = (theta_j - theta0_j) / s0_j,        j in the active set {j : sigma[group[j]] > 0 in the Config},

where s0 is the per-group initial standard deviation (the ``sigma`` of the strategy's params, traced, so a sweep
over it is a vmap) and theta0 the start. Parameters of a group whose configured sigma is 0 are frozen and left out
of the search altogether: the active set is static (from the Config), so the search dimension that sets CMA-ES's
and SNES's learning rates counts only what is searched (phase (b) searches the 198 coupling gains, not the 471
parameters of the whole policy). A std of 1 in x is the configured sigma in theta.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def groups(name: str, num_dims: int, group) -> jax.Array:
    group = jnp.zeros((num_dims,), jnp.int32) if group is None else jnp.asarray(group)
    if group.shape != (num_dims,):
        raise ValueError(f"{name}: group must have shape ({num_dims},), got {group.shape}")
    return group


def check_sigma(name: str, sigma) -> None:
    if not sigma or any(not (np.isfinite(v) and v >= 0) for v in sigma):
        raise ValueError(f"{name}: every sigma must be a finite number >= 0, got {sigma}")
    if not any(v > 0 for v in sigma):
        raise ValueError(f"{name}: at least one sigma must be > 0 (all parameters frozen), got {sigma}")


def active_index(name: str, sigma, group, num_dims: int) -> np.ndarray:
    """Static indices of the searched parameters (their group's configured sigma > 0)."""
    g = np.zeros(num_dims, np.int64) if group is None else np.asarray(group)
    if g.size and g.max() >= len(sigma):
        raise ValueError(f"{name}: group index {int(g.max())} has no sigma (sigma has {len(sigma)} entries)")
    idx = np.flatnonzero(np.asarray(sigma, np.float64)[g] > 0)
    if idx.size == 0:
        raise ValueError(f"{name}: no parameter is searched (every group's sigma is 0)")
    return idx


class Coordinates:
    """theta <-> x for the active set (see the module doc); ``scale`` (n,) is s0 of the active parameters."""

    def __init__(self, idx: np.ndarray, group: jax.Array):
        self.idx = jnp.asarray(idx)
        self.group = group[idx]
        self.n = int(idx.size)

    def scale(self, sigma) -> jax.Array:
        return jnp.asarray(sigma, jnp.float32)[self.group]

    def to_theta(self, theta0: jax.Array, scale: jax.Array, x: jax.Array) -> jax.Array:
        """x (..., n) -> theta (..., D): theta0 with the active entries moved by scale * x."""
        return jnp.broadcast_to(theta0, x.shape[:-1] + theta0.shape).at[..., self.idx].add(scale * x)

    def to_x(self, theta0: jax.Array, scale: jax.Array, theta: jax.Array) -> jax.Array:
        return (theta[..., self.idx] - theta0[self.idx]) / scale


def start(name: str, theta0, num_dims: int) -> jax.Array:
    """The initial theta as float32, its shape checked."""
    theta0 = jnp.asarray(theta0, jnp.float32)
    if theta0.shape != (num_dims,):
        raise ValueError(f"{name}: initial theta must have shape ({num_dims},), got {theta0.shape}")
    return theta0


def best(f: jax.Array, samples: jax.Array, best_fitness: jax.Array, best_theta: jax.Array):
    """The best fitness seen and the sample that had it, after this iteration's fitness ``f`` of ``samples``."""
    i = jnp.argmax(f)
    better = f[i] > best_fitness
    return jnp.where(better, f[i], best_fitness), jnp.where(better, samples[i], best_theta)


def fitness(log_ret: jax.Array) -> jax.Array:
    """Higher is better; NaN (a broken rollout) counts as the worst, like a zero return (-inf)."""
    return jnp.where(jnp.isnan(log_ret), -jnp.inf, log_ret)


def ranks(f: jax.Array) -> jax.Array:
    """0 for the best (highest) fitness, S - 1 for the worst; ties broken by index (stable)."""
    order = jnp.argsort(-f, stable=True)
    return jnp.zeros(f.shape, jnp.int32).at[order].set(jnp.arange(f.shape[0], dtype=jnp.int32))


def centered_ranks(f: jax.Array) -> jax.Array:
    """Rank utilities in [-0.5, 0.5], best +0.5 (Salimans et al. 2017): invariant to any monotone transform."""
    s = f.shape[0]
    return 0.5 - ranks(f).astype(jnp.float32) / max(s - 1, 1)


def returns(log_ret: jax.Array) -> jax.Array:
    """R = exp(log R), 0 for a zero return or a broken rollout (the task's returns lie in [0, 1])."""
    return jnp.exp(fitness(log_ret))


def utility(log_ret: jax.Array, kind: str) -> jax.Array:
    """The per-sample signal a gradient strategy ascends: the returns R, or their centered ranks."""
    if kind == "return":
        return returns(log_ret)
    if kind == "rank":
        return centered_ranks(fitness(log_ret))
    raise ValueError(f"unknown utility {kind!r}; known: return, rank")


UTILITIES = ("return", "rank")
OPTIMIZERS = ("sgd", "adam")


def direction(kind: str):
    """The optax transformation that turns an ascent direction into a step direction (the learning rate is a
    traced param, applied after it, so a sweep over it is a vmap): ``sgd`` is the direction itself, ``adam``
    optax's Adam scaling (Kingma & Ba 2015, its default moments)."""
    import optax

    if kind == "sgd":
        return optax.identity()
    if kind == "adam":
        return optax.scale_by_adam()
    raise ValueError(f"unknown optimizer {kind!r}; known: {', '.join(OPTIMIZERS)}")
