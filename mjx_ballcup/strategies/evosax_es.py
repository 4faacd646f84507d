"""Any distribution-based algorithm of evosax (Lange 2022; ``pip install "mjx_ballcup[evosax]"``) inside the
package's compiled iteration: ``--phase-b.strategy.name evosax:SNES`` (or ``name evosax`` with ``algorithm``), with
the iteration's checkpoints, resume and metric files unchanged.

The algorithm runs in the normalised coordinates of :mod:`mjx_ballcup.strategies._common` (x = 0 at the start,
one unit = the configured ``sigma`` of the parameter's group; groups with sigma 0 are frozen), with evosax's own
default params (its ``std_init`` is then a multiple of sigma). evosax minimises: it is told minus the fitness
(the log return; a broken or zero-return rollout counts as one below the iteration's worst). The key evosax's
``tell`` takes is folded from the strategy's state and the iteration, so a resumed run draws the same numbers.
Population-based algorithms (GA, DE, PSO: their ``init`` takes a population) are refused.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from mjx_ballcup.strategies import _common
from mjx_ballcup.types import Evaluation, Strategy


def installed() -> bool:
    """Whether evosax can be imported (an optional extra)."""
    try:
        import evosax  # noqa: F401
    except ImportError:
        return False
    return True


def algorithm_class(name: str):
    """The evosax distribution-based algorithm class ``name``; a ValueError naming what is wrong."""
    try:
        from evosax import algorithms
        from evosax.algorithms.distribution_based.base import DistributionBasedAlgorithm
    except ImportError:
        raise ValueError('evosax: the evosax package is not installed (pip install "mjx_ballcup[evosax]")') from None
    known = sorted(n for n in dir(algorithms) if isinstance(getattr(algorithms, n), type)
                   and issubclass(getattr(algorithms, n), DistributionBasedAlgorithm))
    cls = getattr(algorithms, name, None)
    if not isinstance(cls, type) or not issubclass(cls, DistributionBasedAlgorithm):
        what = "a population-based algorithm (not supported)" if isinstance(cls, type) else "not an evosax algorithm"
        raise ValueError(f"evosax: {name!r} is {what}; the distribution-based ones: {', '.join(known)}")
    return cls


@dataclasses.dataclass(frozen=True)
class Config:
    name: ClassVar[str] = "evosax"
    algorithm: str = "SNES"  # the evosax class name (distribution-based: SNES, CMA_ES, Open_ES, xNES, PGPE, ...)
    sigma: tuple[float, ...] = (1.0, 0.0, 0.0)  # the unit of the normalised coordinates per group; 0 freezes

    def __post_init__(self):
        _common.check_sigma("evosax", self.sigma)
        # the name checked where evosax is there (without it, make() says it is missing); not the default's: every
        # command builds the default config, and importing evosax's algorithms initialises jax's backend, which
        # must wait for setup_host_devices (the CLI's --host-devices, a multi-process run)
        if self.algorithm != type(self).__dataclass_fields__["algorithm"].default and installed():
            algorithm_class(self.algorithm)


class EvosaxParams(NamedTuple):
    sigma: jax.Array  # (G,)
    es: Any  # the evosax algorithm's params (its defaults), traced


class EvosaxState(NamedTuple):
    theta0: jax.Array  # (D,)
    scale: jax.Array  # (n,)
    es: Any  # the evosax state, in normalised coordinates
    asked: jax.Array  # (S, n) the normalised samples of the last ask (told as drawn, not read back from theta)
    key: jax.Array  # (2,) uint32 key data (checkpoints hold arrays), folded with the iteration for evosax's tell
    best_fitness: jax.Array
    best_theta: jax.Array
    iteration: jax.Array


class EvosaxMetrics(NamedTuple):
    best_fitness: jax.Array
    finite_update: jax.Array  # 1 where evosax's update was kept, 0 where it was non-finite and discarded


def _to_minimise(f: jax.Array) -> jax.Array:
    """Minus the fitness, a non-finite one (-inf: a broken or zero-return rollout) one below the worst finite."""
    finite = jnp.isfinite(f)
    worst = jnp.min(jnp.where(finite, f, jnp.inf))
    worst = jnp.where(jnp.isfinite(worst), worst, 0.0)
    return -jnp.where(finite, f, worst - 1.0)


def make(config: Config, num_dims: int, num_samples: int, *, group=None, log_basis=None) -> Strategy:
    del log_basis
    group = _common.groups("evosax", num_dims, group)
    coords = _common.Coordinates(_common.active_index("evosax", config.sigma, group, num_dims), group)
    es = algorithm_class(config.algorithm)(population_size=num_samples, solution=jnp.zeros((coords.n,), jnp.float32))

    def default_params() -> EvosaxParams:
        return EvosaxParams(sigma=jnp.asarray(config.sigma, jnp.float32), es=es.default_params)

    def init_fn(key, theta0, params: EvosaxParams) -> EvosaxState:
        theta0 = _common.start("evosax", theta0, num_dims)
        k_es, k_tell = jax.random.split(key)
        st = es.init(k_es, jnp.zeros((coords.n,), jnp.float32), params.es)
        return EvosaxState(theta0=theta0, scale=coords.scale(params.sigma), es=st,
                           asked=jnp.zeros((num_samples, coords.n), jnp.float32), key=jax.random.key_data(k_tell),
                           best_fitness=jnp.float32(-jnp.inf), best_theta=theta0, iteration=jnp.zeros((), jnp.int32))

    def ask_fn(key, state: EvosaxState, params: EvosaxParams):
        x, st = es.ask(key, state.es, params.es)
        return coords.to_theta(state.theta0, state.scale, x), state._replace(es=st, asked=x)

    def tell_fn(state: EvosaxState, samples, evaluation: Evaluation, params: EvosaxParams):
        f = _common.fitness(evaluation.log_ret)
        # the samples as asked where they are (near convergence theta's float32 rounding exceeds evosax's steps, and
        # a CMA-ES told the rounded ones sees steps its std cannot explain and blows up), else read back from theta
        same = jnp.all(coords.to_theta(state.theta0, state.scale, state.asked) == samples, axis=-1, keepdims=True)
        x = jnp.where(same, state.asked, coords.to_x(state.theta0, state.scale, samples))
        key = jax.random.fold_in(jax.random.wrap_key_data(state.key), state.iteration)
        st, _ = es.tell(key, x, _to_minimise(f), state.es, params.es)
        # an update with a non-finite number (a std underflowing after convergence to float32 precision) is
        # discarded: the search stays where it was rather than turning NaN
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(st)
                                    if jnp.issubdtype(v.dtype, jnp.floating)]))
        st = jax.tree.map(lambda new, old: jnp.where(finite, new, old), st, state.es)
        bf, bt = _common.best(f, samples, state.best_fitness, state.best_theta)
        new = state._replace(es=st, best_fitness=bf, best_theta=bt, iteration=state.iteration + 1)
        return new, EvosaxMetrics(best_fitness=bf, finite_update=finite.astype(jnp.float32))

    return Strategy(name=Config.name, num_dims=num_dims, num_samples=num_samples, default_params=default_params,
                    init=init_fn, ask=ask_fn, tell=tell_fn,
                    mean=lambda state: coords.to_theta(state.theta0, state.scale, es.get_mean(state.es)),
                    metrics_fields=EvosaxMetrics._fields)


Params = EvosaxParams  # the traced numbers
