"""CMA-ES (Hansen & Ostermeier 2001; Hansen 2016, *The CMA evolution strategy: a tutorial*), full covariance.

The (mu/mu_w, lambda)-CMA-ES exactly as Hansen's own minimal reference implementation ``cma.purecma`` (pycma 4)
computes it, with its eigen decomposition every iteration (purecma's ``lazy_gap_evals = 0``):

    x_i = m + sigma B D z_i,  z_i ~ N(0, I),                     lambda = S samples, the best mu = S // 2 recombined
    m' = sum_i w_i x_{i:lambda},  w_i ∝ log(lambda/2 + 1/2) - log i,  mu_eff = 1 / sum w_i^2
    p_s' = (1 - c_s) p_s + sqrt(c_s (2 - c_s) mu_eff) C^(-1/2) (m' - m) / sigma
    h_s = ||p_s'||^2 / n / (1 - (1 - c_s)^(2 (g + 1))) < 2 + 4 / (n + 1)
    p_c' = (1 - c_c) p_c + h_s sqrt(c_c (2 - c_c) mu_eff) (m' - m) / sigma
    C' = (1 - c_1a - c_mu) C + c_1 p_c' p_c'^T + c_mu sum_i w_i y_i y_i^T,  y_i = (x_{i:lambda} - m) / sigma,
         c_1a = c_1 (1 - (1 - h_s) c_c (2 - c_c))
    sigma' = sigma exp(min(1, (c_s / d_s) (||p_s'||^2 / n - 1) / 2))

with purecma's constants (c_c, c_s, c_1, c_mu, d_s = 2 mu_eff / lambda + 0.3 + c_s). It runs in the normalised
coordinates of :mod:`mjx_ballcup.strategies._common` (x = (theta - theta0) / s0 on the searched parameters), starting
at m = 0, C = I, sigma = 1, so its first samples have the std per group given by ``sigma``, as PoWER's do. tests/
test_strategies.py holds its numbers against purecma's on the same samples and fitness values, step after step.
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
    """CMA-ES settings (every default defined here once). The population is the phase's samples per iteration."""

    name: ClassVar[str] = "cmaes"
    sigma: tuple[float, ...] = (1.0, 0.0, 0.0)  # initial std per parameter group (w, kappa, delta); 0 freezes

    def __post_init__(self):
        _common.check_sigma("cmaes", self.sigma)


class CMAParams(NamedTuple):
    sigma: jax.Array  # (G,) initial std per group: the unit of the normalised coordinates


class CMAState(NamedTuple):
    theta0: jax.Array  # (D,) the start; frozen parameters stay here
    scale: jax.Array  # (n,) s0 of the searched parameters
    mean: jax.Array  # (n,) m, normalised
    step: jax.Array  # () sigma
    cov: jax.Array  # (n, n) C
    basis: jax.Array  # (n, n) B, eigenvectors of C (columns)
    root: jax.Array  # (n,) D, square roots of C's eigenvalues
    path_c: jax.Array  # (n,) p_c
    path_s: jax.Array  # (n,) p_s
    best_fitness: jax.Array  # ()
    best_theta: jax.Array  # (D,)
    iteration: jax.Array  # () int32, g


class CMAMetrics(NamedTuple):
    best_fitness: jax.Array  # () best fitness seen so far
    step_size: jax.Array  # () sigma after the update
    axis_ratio: jax.Array  # () sqrt(max / min eigenvalue of C)


def constants(n: int, lam: int) -> dict:
    """purecma's strategy parameters for dimension n and population lam (CMAESParameters)."""
    mu = lam // 2
    w = [math.log(lam / 2 + 0.5) - math.log(i + 1) for i in range(mu)]
    w = [v / sum(w) for v in w]
    mueff = 1.0 / sum(v * v for v in w)
    cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
    cs = (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    damps = 2 * mueff / lam + 0.3 + cs
    chi = n**0.5 * (1 - 1 / (4 * n) + 1 / (21 * n**2))
    return dict(mu=mu, weights=w, mueff=mueff, cc=cc, cs=cs, c1=c1, cmu=cmu, damps=damps, chi=chi)


def make(config: Config, num_dims: int, num_samples: int, *, group=None, log_basis=None) -> Strategy:
    """CMA-ES behind :class:`mjx_ballcup.types.Strategy` (``log_basis`` is not used)."""
    del log_basis
    if num_samples < 2:
        raise ValueError(f"cmaes needs at least 2 samples per iteration (it recombines the best half), got "
                         f"{num_samples}")
    group = _common.groups("cmaes", num_dims, group)
    coords = _common.Coordinates(_common.active_index("cmaes", config.sigma, group, num_dims), group)
    n, lam = coords.n, num_samples
    k = constants(n, lam)
    mu, w = k["mu"], jnp.asarray(k["weights"], jnp.float32)
    cs, cc, c1, cmu, damps, mueff = k["cs"], k["cc"], k["c1"], k["cmu"], k["damps"], k["mueff"]

    def default_params() -> CMAParams:
        return CMAParams(sigma=jnp.asarray(config.sigma, jnp.float32))

    def init_fn(key, theta0, params: CMAParams) -> CMAState:
        del key
        theta0 = _common.start("cmaes", theta0, num_dims)
        eye = jnp.eye(n, dtype=jnp.float32)
        zeros = jnp.zeros((n,), jnp.float32)
        return CMAState(theta0=theta0, scale=coords.scale(params.sigma), mean=zeros, step=jnp.float32(1.0), cov=eye,
                        basis=eye, root=jnp.ones((n,), jnp.float32), path_c=zeros, path_s=zeros,
                        best_fitness=jnp.float32(-jnp.inf), best_theta=theta0, iteration=jnp.zeros((), jnp.int32))

    def ask_fn(key, state: CMAState, params):
        z = jax.random.normal(key, (lam, n), jnp.float32)
        x = state.mean + state.step * (z * state.root) @ state.basis.T
        return coords.to_theta(state.theta0, state.scale, x), state

    def tell_fn(state: CMAState, samples, evaluation: Evaluation, params):
        f = _common.fitness(evaluation.log_ret)
        order = jnp.argsort(-f, stable=True)
        x = coords.to_x(state.theta0, state.scale, samples)[order[:mu]]  # (mu, n), best first
        m_old, sig = state.mean, state.step
        m = w @ x
        y = m - m_old
        inv_sqrt_y = state.basis @ ((state.basis.T @ y) / state.root)  # C^(-1/2) y
        ps = (1 - cs) * state.path_s + math.sqrt(cs * (2 - cs) * mueff) / sig * inv_sqrt_y
        evals = lam * (state.iteration + 1)
        hsig = (jnp.sum(ps**2) / n / (1 - (1 - cs) ** (2.0 * evals / lam)) < 2 + 4.0 / (n + 1)).astype(jnp.float32)
        pc = (1 - cc) * state.path_c + math.sqrt(cc * (2 - cc) * mueff) / sig * hsig * y
        c1a = c1 * (1 - (1 - hsig**2) * cc * (2 - cc))
        dx = x - m_old
        cov = (1 - c1a - cmu * jnp.sum(w)) * state.cov + c1 * jnp.outer(pc, pc) + (cmu / sig**2) * (dx.T * w) @ dx
        cov = 0.5 * (cov + cov.T)
        step = sig * jnp.exp(jnp.minimum(1.0, (cs / damps) * (jnp.sum(ps**2) / n - 1) / 2))
        ev, basis = jnp.linalg.eigh(cov)
        root = jnp.sqrt(jnp.maximum(ev, 1e-20))
        top = f[order[0]]
        better = top > state.best_fitness
        new = CMAState(theta0=state.theta0, scale=state.scale, mean=m, step=step, cov=cov, basis=basis, root=root,
                       path_c=pc, path_s=ps, best_fitness=jnp.where(better, top, state.best_fitness),
                       best_theta=jnp.where(better, samples[order[0]], state.best_theta),
                       iteration=state.iteration + 1)
        return new, CMAMetrics(best_fitness=new.best_fitness, step_size=step, axis_ratio=root.max() / root.min())

    return Strategy(name=Config.name, num_dims=num_dims, num_samples=num_samples, default_params=default_params,
                    init=init_fn, ask=ask_fn, tell=tell_fn,
                    mean=lambda state: coords.to_theta(state.theta0, state.scale, state.mean),
                    metrics_fields=CMAMetrics._fields)


Params = CMAParams  # the traced numbers (a sweep over them is a vmap, and reuses the compiled program)
