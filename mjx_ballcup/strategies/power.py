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

Two options of the paper's PoWER (Kober & Peters 2009), both off by default:

* **Time-varying update** (``log_q`` in :func:`tell`): the state-action value Q_i(t) = sum_{s>=t} r_i(s) is
  weighted per parameter by its basis function's activation W_j(t),
      theta_j' = theta_j + sum_i eps_ij sum_t W_j(t) Q_i(t) / sum_i sum_t W_j(t) Q_i(t),
  so a parameter only takes credit for rewards that came after it acted. W_j is the diagonal of
  phi phi^T / (phi^T phi) for the normalised kernels phi (:func:`time_varying_log_q` takes its log; the
  exploration sigma of a group cancels). With a single reward at the end, or W = 1, this is the episodic
  update. The buffer then holds, per rollout, one log-weight per parameter.
* **Variance adaptation** (``PowerConfig.adapt_variance``): after each update the exploration variance of
  each parameter moves towards the return-weighted spread of this iteration's exploration,
      sigma_j'^2 = (1 - eta) sigma_j^2 + eta sum_i w_ij eps_ij^2,   w_ij = Q_ij / sum_i Q_ij (this iteration),
  kept within [sigma_floor, 1] x the sigma given in :class:`PowerParams` (a factor in the state). The
  spread is taken over this iteration's draws, not the importance-sampling buffer: the buffer's best
  rollout sits on the mean once the mean has moved to it, and its spread collapsed sigma to the floor
  within a few iterations on a quadratic (tests/test_power.py); eta (default 0.2) smooths the
  noisy estimate. It needs at least 2 samples per iteration (with one, the weight is always 1 and sigma
  random-walks).

And one schedule, off by default (``sigma_decay`` = 1): **sigma decay**, sigma_j' = max(d sigma_j, sigma_floor
sigma0_j) after every update, a geometric annealing of the exploration (with variance adaptation, applied to the
adapted sigma). With a weak selection signal (noisy returns, nearly uniform weights over the buffer) PoWER's mean
random-walks with steps of about sigma / sqrt(K) per parameter; the decay lets early iterations explore widely
and the last ones settle.

The optimiser knows no physics: ``init / ask / tell`` over a :class:`PowerState` pytree, sizes static in
:class:`PowerConfig`, numbers traced in :class:`PowerParams`. :func:`make` wraps them behind the
package's :class:`mjx_ballcup.types.Strategy` interface, with the settings of :class:`Config`.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup.types import Evaluation, Strategy


@dataclasses.dataclass(frozen=True)
class PowerConfig:
    num_dims: int  # D, length of the flat parameter vector
    num_samples: int  # rollouts (exploration samples) per iteration
    buffer_size: int = 10  # K, best rollouts kept for importance sampling
    reuse_history: bool = True  # False: the buffer holds only this iteration's best K (no importance sampling)
    adapt_variance: bool = False  # sigma follows the return-weighted spread of the exploration (module doc)

    def __post_init__(self):
        if self.num_dims < 1 or self.num_samples < 1 or self.buffer_size < 1:
            raise ValueError(f"num_dims, num_samples and buffer_size must be >= 1, got {self}")
        if self.adapt_variance and self.num_samples < 2:
            raise ValueError("adapt_variance needs num_samples >= 2: with one rollout per iteration its weight is "
                             "always 1 and the adapted sigma is a random walk")


class PowerParams(NamedTuple):
    sigma: jax.Array  # (D,) exploration std per parameter (0 freezes that parameter); (G,) per group in make()
    sigma_floor: jax.Array = np.float32(0.1)  # () with adapt_variance or sigma_decay: sigma never below this x sigma
    sigma_rate: jax.Array = np.float32(0.2)  # () with adapt_variance: eta, how fast sigma^2 follows the spread
    sigma_decay: jax.Array = np.float32(1.0)  # () sigma x this after every update (1: constant), down to sigma_floor


class PowerState(NamedTuple):
    mean: jax.Array  # (D,) current theta
    buffer_theta: jax.Array  # (K, D) parameters of the best rollouts so far
    buffer_log_ret: jax.Array  # (K,) their log-returns (-inf: empty or zero return), ranks the buffer
    buffer_log_q: jax.Array  # (K, D) their per-parameter log-weights (= log-return unless time-varying)
    sigma_scale: jax.Array  # (D,) current sigma / PowerParams.sigma (1 unless adapt_variance)
    iteration: jax.Array  # () int32


class PowerMetrics(NamedTuple):
    all_zero: jax.Array  # () bool, no positive return in the buffer: theta did not move
    best_log_ret: jax.Array  # () best log-return in the buffer
    step_norm: jax.Array  # () |theta' - theta|
    effective_samples: jax.Array  # () 1 / sum w_i^2 of the importance weights (mean over parameters)
    mean_sigma_scale: jax.Array  # () mean of sigma_scale after the update


def init(config: PowerConfig, mean) -> PowerState:
    mean = jnp.asarray(mean, jnp.float32)
    if mean.shape != (config.num_dims,):
        raise ValueError(f"initial theta must have shape ({config.num_dims},), got {mean.shape}")
    return PowerState(mean=mean, buffer_theta=jnp.zeros((config.buffer_size, config.num_dims), jnp.float32),
                      buffer_log_ret=jnp.full((config.buffer_size,), -jnp.inf, jnp.float32),
                      buffer_log_q=jnp.full((config.buffer_size, config.num_dims), -jnp.inf, jnp.float32),
                      sigma_scale=jnp.ones((config.num_dims,), jnp.float32),
                      iteration=jnp.zeros((), jnp.int32))


def ask(key: jax.Array, config: PowerConfig, state: PowerState, params: PowerParams) -> jax.Array:
    """Exploration samples theta + eps, shape (num_samples, D)."""
    eps = jax.random.normal(key, (config.num_samples, config.num_dims)) * (params.sigma * state.sigma_scale)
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


def time_varying_log_q(log_rewards, log_basis) -> jax.Array:
    """Per-parameter log-weights log sum_t W_j(t) Q_i(t) of the time-varying update.

    Args:
      log_rewards: (S, T) log of each rollout's reward per step (-inf where it is 0), or (S, P, T) for S
        samples each run from P initial conditions (their Q(t) is averaged over P).
      log_basis: (T, D) log W_j(t), the activation of parameter j at step t (see :func:`mjx_ballcup.dmp.kernel_log_basis`).
    Returns (S, D); a row is -inf where the rollout earned nothing while that parameter acted.
    """
    log_rewards = jnp.asarray(log_rewards, jnp.float32)
    log_basis = jnp.asarray(log_basis, jnp.float32)
    if log_rewards.ndim == 2:
        log_rewards = log_rewards[:, None]
    if log_rewards.ndim != 3 or log_basis.ndim != 2 or log_rewards.shape[-1] != log_basis.shape[0]:
        raise ValueError(f"need log_rewards (S, T) or (S, P, T) and log_basis (T, D) with the same T, got "
                         f"{log_rewards.shape} and {log_basis.shape}")
    # reward-to-go in log space: log Q(t) = logsumexp_{s >= t} log r(s)
    log_q_t = jax.lax.cumlogsumexp(log_rewards, axis=2, reverse=True)
    log_q_t = jax.nn.logsumexp(log_q_t, axis=1) - jnp.log(log_rewards.shape[1])  # mean over P
    top = jnp.max(log_q_t, axis=-1, keepdims=True)
    top_safe = jnp.where(jnp.isfinite(top), top, 0.0)
    acc = jnp.exp(log_q_t - top_safe) @ jnp.exp(log_basis)  # (S, D), each Q scaled to max 1: no underflow
    return jnp.where(jnp.isfinite(top) & (acc > 0), jnp.log(acc) + top_safe, -jnp.inf)


def tell(config: PowerConfig, state: PowerState, samples: jax.Array, log_ret: jax.Array,
         log_q: jax.Array | None = None, params: PowerParams | None = None):
    """Merge this iteration's rollouts into the buffer and update theta. Returns (state, PowerMetrics).

    Args:
      samples: (num_samples, D) the parameters the rollouts ran with (from :func:`ask`).
      log_ret: (num_samples,) their log-returns (-inf for a zero return; NaN is treated as -inf); they
        rank the rollouts for the importance-sampling buffer.
      log_q: optional (num_samples, D) per-parameter log-weights of the time-varying update
        (:func:`time_varying_log_q`); default: ``log_ret`` for every parameter (the episodic update).
      params: the :class:`PowerParams` of :func:`ask`; needed with ``config.adapt_variance``.
    """
    if config.adapt_variance and params is None:
        raise ValueError("adapt_variance needs the PowerParams (the sigma it adapts) passed to tell")
    s, d = config.num_samples, config.num_dims
    if samples.shape != (s, d) or log_ret.shape != (s,):
        raise ValueError(f"need samples ({s}, {d}) and log_ret ({s},), got {samples.shape} and {log_ret.shape}")
    log_ret = jnp.where(jnp.isnan(log_ret), -jnp.inf, log_ret)
    if log_q is None:
        log_q = jnp.broadcast_to(log_ret[:, None], (s, d))
    elif log_q.shape != (s, d):
        raise ValueError(f"log_q must have shape ({s}, {d}), got {log_q.shape}")
    log_q = jnp.where(jnp.isnan(log_q) | ~jnp.isfinite(log_ret)[:, None], -jnp.inf, log_q)
    keep_old = config.reuse_history
    old_lr = state.buffer_log_ret if keep_old else jnp.full_like(state.buffer_log_ret, -jnp.inf)
    old_lq = state.buffer_log_q if keep_old else jnp.full_like(state.buffer_log_q, -jnp.inf)
    theta = jnp.concatenate([state.buffer_theta, samples])
    lr = jnp.concatenate([old_lr, log_ret])
    lq = jnp.concatenate([old_lq, log_q])
    best, idx = jax.lax.top_k(lr, config.buffer_size)
    best_theta, best_lq = theta[idx], lq[idx]  # (K, D)
    valid = jnp.isfinite(best_lq)
    any_valid = jnp.any(valid, axis=0)  # (D,) some positive weight for that parameter
    w = jax.nn.softmax(jnp.where(valid, best_lq, -1e30), axis=0)
    w = jnp.where(valid & any_valid, w, 0.0)
    eps = best_theta - state.mean
    step = jnp.where(any_valid, jnp.sum(w * eps, axis=0), 0.0)
    scale = state.sigma_scale
    if config.adapt_variance:
        sigma0 = jnp.broadcast_to(jnp.asarray(params.sigma, jnp.float32), (d,))
        cur_valid = jnp.isfinite(log_q)
        cur_any = jnp.any(cur_valid, axis=0)
        wc = jax.nn.softmax(jnp.where(cur_valid, log_q, -1e30), axis=0)
        wc = jnp.where(cur_valid & cur_any, wc, 0.0)
        spread2 = jnp.sum(wc * (samples - state.mean) ** 2, axis=0)
        var = (1.0 - params.sigma_rate) * (scale * sigma0) ** 2 + params.sigma_rate * spread2
        adapted = jnp.clip(jnp.sqrt(var) / jnp.where(sigma0 > 0, sigma0, 1.0), params.sigma_floor, 1.0)
        scale = jnp.where(cur_any & (sigma0 > 0), adapted, scale)
    if params is not None:  # the decay schedule (1: none); scale >= sigma_floor already, so this keeps it there
        scale = jnp.maximum(scale * params.sigma_decay, params.sigma_floor)
    new = PowerState(mean=state.mean + step, buffer_theta=best_theta, buffer_log_ret=best, buffer_log_q=best_lq,
                     sigma_scale=scale, iteration=state.iteration + 1)
    ess = jnp.where(any_valid, 1.0 / jnp.maximum(jnp.sum(w**2, axis=0), 1e-30), 0.0)
    metrics = PowerMetrics(all_zero=~jnp.any(any_valid), best_log_ret=best[0], step_norm=jnp.linalg.norm(step),
                           effective_samples=jnp.mean(ess), mean_sigma_scale=jnp.mean(scale))
    return new, metrics


def group_sigma(group_index: np.ndarray, sigmas) -> jax.Array:
    """Per-parameter sigma (D,) from one sigma per group (e.g. for w, kappa, delta)."""
    return jnp.asarray(np.asarray(sigmas, np.float32)[np.asarray(group_index)])


# ------------------------------------------------------------------------------------ the Strategy interface


@dataclasses.dataclass(frozen=True)
class Config:
    """PoWER's settings in a learning phase (every default defined here once)."""

    name: ClassVar[str] = "power"
    sigma: tuple[float, ...] = (1.0, 0.0, 0.0)  # exploration std per parameter group (w, kappa, delta); 0 freezes
    buffer_size: int = 10  # K best rollouts of the history reused by importance sampling
    reuse_history: bool = True  # importance sampling over the whole history (False: this iteration only)
    time_varying: bool = False  # reward-to-go weighted by kernel activation (module doc)
    adapt_variance: bool = False  # exploration std follows the return-weighted spread (module doc)
    sigma_floor: float = 0.1  # with adapt_variance or sigma_decay: the lowest std, as a fraction of sigma
    sigma_rate: float = 0.2  # with adapt_variance: eta, how fast sigma^2 follows the spread
    sigma_decay: float = 1.0  # sigma x this after every update, down to sigma_floor (1: constant; module doc)

    def __post_init__(self):
        if any(not (v >= 0 and np.isfinite(v)) for v in self.sigma):
            raise ValueError(f"power: every sigma must be a finite number >= 0, got {self.sigma}")
        if self.buffer_size < 1:
            raise ValueError(f"power: buffer_size must be >= 1, got {self.buffer_size}")
        if not 0 < self.sigma_decay <= 1:
            raise ValueError(f"power: sigma_decay must be in (0, 1], got {self.sigma_decay}")
        if not 0 <= self.sigma_floor <= 1 or not 0 < self.sigma_rate <= 1:
            raise ValueError(f"power: need 0 <= sigma_floor <= 1 and 0 < sigma_rate <= 1, got {self.sigma_floor}, "
                             f"{self.sigma_rate}")


def make(config: Config, num_dims: int, num_samples: int, *, group=None, log_basis=None) -> Strategy:
    """PoWER behind :class:`mjx_ballcup.types.Strategy`.

    Args:
      group: (D,) int, the group of each parameter (indexes ``config.sigma``); default: all in group 0.
      log_basis: (T, D) log kernel activation per parameter and step, needed with ``config.time_varying``.
    Its params (:class:`PowerParams`) hold sigma per group, so a sweep over sigma is a vmap.
    """
    pcfg = PowerConfig(num_dims=num_dims, num_samples=num_samples, buffer_size=config.buffer_size,
                       reuse_history=config.reuse_history, adapt_variance=config.adapt_variance)
    group = jnp.zeros((num_dims,), jnp.int32) if group is None else jnp.asarray(group)
    if group.shape != (num_dims,):
        raise ValueError(f"power: group must have shape ({num_dims},), got {group.shape}")
    if config.time_varying and log_basis is None:
        raise ValueError("power: the time-varying update needs the kernel activations (log_basis)")

    def per_parameter(params: PowerParams) -> PowerParams:
        return params._replace(sigma=jnp.asarray(params.sigma, jnp.float32)[group])

    def default_params() -> PowerParams:
        return PowerParams(sigma=jnp.asarray(config.sigma, jnp.float32), sigma_floor=jnp.float32(config.sigma_floor),
                           sigma_rate=jnp.float32(config.sigma_rate), sigma_decay=jnp.float32(config.sigma_decay))

    def init_fn(key, theta0, params):
        del key, params
        return init(pcfg, theta0)

    def ask_fn(key, state, params):
        return ask(key, pcfg, state, per_parameter(params)), state

    def tell_fn(state, samples, evaluation: Evaluation, params):
        log_q = time_varying_log_q(evaluation.log_rewards, log_basis) if config.time_varying else None
        return tell(pcfg, state, samples, evaluation.log_ret, log_q, per_parameter(params))

    return Strategy(name=Config.name, num_dims=num_dims, num_samples=num_samples, default_params=default_params,
                    init=init_fn, ask=ask_fn, tell=tell_fn, mean=lambda state: state.mean,
                    metrics_fields=PowerMetrics._fields)


Params = PowerParams  # the traced numbers (a sweep over them is a vmap, and reuses the compiled program)
