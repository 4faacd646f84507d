"""PoWER: Policy learning by Weighting Exploration with the Returns (paper §III-B), episodic form.

    theta' = theta + sum_i eps_i Q_i / sum_i Q_i,      eps_i = theta_i - theta,   Q_i = R_i >= 0

Exploration is ``theta_i = theta + eps_i``, ``eps_i ~ N(0, diag(sigma^2))``, drawn once per rollout and
held for it; sigma is given per parameter (per group: w, kappa, delta have different scales).

Importance sampling as in Kober's reference code: the update sums over the best K rollouts of the
whole history (this iteration's and all earlier ones), their exploration re-expressed relative to the
current theta; rollouts with zero return carry no weight and drop out.

The weights ``Q_i / sum Q`` are computed as a softmax of log-returns, so that returns below float32's
range (exp(-100) for a 10 cm miss at alpha = 1e4) do not turn the update into 0/0: pass log R
(:func:`mjx_ballcup.env.task_signals` computes it without underflow) or R itself through
:func:`log_returns`. An iteration in which no rollout of the buffer has a positive return leaves theta
where it is and says so in the metrics (``all_zero``).

The optimiser knows no physics: ``init / ask / tell`` over a :class:`PowerState` pytree, sizes static in
:class:`PowerConfig`, numbers traced in :class:`PowerParams`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class PowerConfig:
    num_dims: int  # D, length of the flat parameter vector
    num_samples: int  # rollouts (exploration samples) per iteration
    buffer_size: int = 10  # K, best rollouts kept for importance sampling
    reuse_history: bool = True  # False: the buffer holds only this iteration's best K (no importance sampling)

    def __post_init__(self):
        if self.num_dims < 1 or self.num_samples < 1 or self.buffer_size < 1:
            raise ValueError(f"num_dims, num_samples and buffer_size must be >= 1, got {self}")


class PowerParams(NamedTuple):
    sigma: jax.Array  # (D,) exploration std per parameter (0 freezes that parameter)


class PowerState(NamedTuple):
    mean: jax.Array  # (D,) current theta
    buffer_theta: jax.Array  # (K, D) parameters of the best rollouts so far
    buffer_log_ret: jax.Array  # (K,) their log-returns (-inf: empty or zero return)
    iteration: jax.Array  # () int32


class PowerMetrics(NamedTuple):
    all_zero: jax.Array  # () bool, no positive return in the buffer: theta did not move
    best_log_ret: jax.Array  # () best log-return in the buffer
    step_norm: jax.Array  # () |theta' - theta|
    effective_samples: jax.Array  # () 1 / sum w_i^2 of the importance weights


def init(config: PowerConfig, mean) -> PowerState:
    mean = jnp.asarray(mean, jnp.float32)
    if mean.shape != (config.num_dims,):
        raise ValueError(f"initial theta must have shape ({config.num_dims},), got {mean.shape}")
    return PowerState(mean=mean, buffer_theta=jnp.zeros((config.buffer_size, config.num_dims), jnp.float32),
                      buffer_log_ret=jnp.full((config.buffer_size,), -jnp.inf, jnp.float32),
                      iteration=jnp.zeros((), jnp.int32))


def ask(key: jax.Array, config: PowerConfig, state: PowerState, params: PowerParams) -> jax.Array:
    """Exploration samples theta + eps, shape (num_samples, D)."""
    eps = jax.random.normal(key, (config.num_samples, config.num_dims)) * params.sigma
    return state.mean + eps


def _raise_if_negative(any_negative):
    if bool(any_negative):
        raise ValueError("PoWER needs non-negative returns (they weight the exploration); got a negative "
                         "return. Shift or exponentiate the reward so that every return is >= 0.")


def log_returns(returns) -> jax.Array:
    """log R for returns R >= 0 (log 0 = -inf); a negative return raises a ValueError, also under jit."""
    returns = jnp.asarray(returns)
    negative = jnp.any(returns < 0) | jnp.any(jnp.isnan(returns))
    if isinstance(negative, jax.core.Tracer):
        jax.debug.callback(_raise_if_negative, negative)
    else:
        _raise_if_negative(negative)
    return jnp.log(jnp.maximum(returns, 0.0))


def tell(config: PowerConfig, state: PowerState, samples: jax.Array, log_ret: jax.Array):
    """Merge this iteration's rollouts into the buffer and update theta. Returns (state, PowerMetrics).

    Args:
      samples: (num_samples, D) the parameters the rollouts ran with (from :func:`ask`).
      log_ret: (num_samples,) their log-returns (-inf for a zero return; NaN is treated as -inf).
    """
    log_ret = jnp.where(jnp.isnan(log_ret), -jnp.inf, log_ret)
    old_lr = state.buffer_log_ret if config.reuse_history else jnp.full_like(state.buffer_log_ret, -jnp.inf)
    theta = jnp.concatenate([state.buffer_theta, samples])
    lr = jnp.concatenate([old_lr, log_ret])
    best, idx = jax.lax.top_k(lr, config.buffer_size)
    best_theta = theta[idx]
    any_valid = jnp.isfinite(best[0])
    w = jax.nn.softmax(jnp.where(any_valid, best, 0.0))
    w = jnp.where(any_valid & jnp.isfinite(best), w, 0.0)
    step = jnp.sum(w[:, None] * (best_theta - state.mean), axis=0)
    step = jnp.where(any_valid, step, 0.0)
    new = PowerState(mean=state.mean + step, buffer_theta=best_theta, buffer_log_ret=best,
                     iteration=state.iteration + 1)
    metrics = PowerMetrics(all_zero=~any_valid, best_log_ret=best[0], step_norm=jnp.linalg.norm(step),
                           effective_samples=jnp.where(any_valid, 1.0 / jnp.sum(w**2), 0.0))
    return new, metrics


def group_sigma(group_index: np.ndarray, sigmas) -> jax.Array:
    """Per-parameter sigma (D,) from one sigma per group (e.g. for w, kappa, delta)."""
    return jnp.asarray(np.asarray(sigmas, np.float32)[np.asarray(group_index)])
