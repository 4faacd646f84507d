"""Imitation by locally weighted regression (paper §III-A; Ijspeert, Nakanishi & Schaal).

From demonstrated positions sampled at any rate (e.g. 120 Hz motion capture, possibly noisy):
  1. positions at the control rate by local cubic regression with Gaussian weights (a smoothing filter
     that also resamples; :func:`local_derivatives` also gives its analytic derivatives), then velocities
     and accelerations by the differences that the semi-implicit Euler step of :func:`dmp.step` uses;
  2. regression targets of eq. 6 solved for f:
         f_target = (xddot / tau^2 - alpha_g (beta_g (g - x) - xdot / tau)) / ((g - x0) + a)
     (with v = xdot / tau, vdot = xddot / tau);
  3. one weighted least-squares fit per kernel, w_ik = sum_t psi_i z f_k / (sum_t psi_i z^2 + ridge).

Bootstrapping as the paper does: gbar is fitted to the external variable first (ball relative to cup),
then the cup primitive. kappa and delta cannot be imitated (a demonstration shows no deviations): they
start at zero, or at the hand-tuned values of :func:`mjx_ballcup.coupling.hand_tuned`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mjx_ballcup import coupling, dmp


class DemonstrationError(ValueError):
    """A demonstration that cannot be imitated; the message says what is wrong."""


class Demonstration(NamedTuple):
    time: np.ndarray  # (T,) seconds, strictly increasing
    positions: np.ndarray  # (T, K)


def validate(time, positions, *, num_dofs: int | None = None, min_samples: int = 10,
             name: str = "demonstration") -> Demonstration:
    """Check a demonstration and return it as float64 arrays; raises :class:`DemonstrationError`."""
    for what, a in (("time stamps", time), ("positions", positions)):
        if np.asarray(a).dtype.kind not in "fiu":
            raise DemonstrationError(f"{name}: {what} must be real numbers, not {np.asarray(a).dtype}")
    time = np.asarray(time, np.float64)
    positions = np.asarray(positions, np.float64)
    if time.ndim != 1:
        raise DemonstrationError(f"{name}: time stamps must be a 1-D array, got shape {time.shape}")
    if positions.ndim != 2:
        raise DemonstrationError(f"{name}: positions must have shape (T, K), got {positions.shape}")
    if positions.shape[0] != time.shape[0]:
        raise DemonstrationError(f"{name}: {time.shape[0]} time stamps but {positions.shape[0]} position samples")
    if num_dofs is not None and positions.shape[1] != num_dofs:
        raise DemonstrationError(f"{name}: positions have {positions.shape[1]} dimensions, the primitive has {num_dofs}")
    if time.shape[0] < min_samples:
        raise DemonstrationError(f"{name}: too short, {time.shape[0]} samples (need at least {min_samples})")
    if not np.all(np.isfinite(time)):
        raise DemonstrationError(f"{name}: time stamps contain NaN or inf")
    bad = ~np.isfinite(positions)
    if bad.any():
        i = int(np.argwhere(bad)[0][0])
        raise DemonstrationError(f"{name}: positions contain NaN or inf (first at sample {i}, t={time[i]:.4f} s)")
    steps = np.diff(time)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        raise DemonstrationError(f"{name}: time stamps must be strictly increasing (sample {i + 1}: "
                                 f"{time[i + 1]:.6f} s after {time[i]:.6f} s)")
    return Demonstration(time, positions)


def local_derivatives(time, positions, query, bandwidth: float):
    """Positions, velocities, accelerations at ``query`` times by local cubic regression.

    Args:
      time: (T,), positions: (T, K) samples; query: (Q,) times within [time[0], time[-1]];
      bandwidth: std (s) of the Gaussian weights; about 2-3 sample intervals for clean data, larger for noise.
    Returns: pos, vel, acc, each (Q, K).
    """
    dt = time[None, :] - query[:, None]  # (Q, T)
    wts = np.exp(-0.5 * (dt / bandwidth) ** 2)
    basis = np.stack([np.ones_like(dt), dt, dt**2, dt**3], axis=-1)  # (Q, T, 4)
    a = np.einsum("qt,qti,qtj->qij", wts, basis, basis) + 1e-12 * np.eye(4)
    b = np.einsum("qt,qti,tk->qik", wts, basis, positions)
    coef = np.linalg.solve(a, b)  # (Q, 4, K)
    return coef[:, 0], coef[:, 1], 2 * coef[:, 2]


def forcing_targets(config: dmp.DMPConfig, params: dmp.DMPParams, x, xd, xdd):
    """f_target for positions, velocities, accelerations (Q, K) (eq. 6 solved for f)."""
    tau = float(params.tau)
    g, x0, amp = (np.asarray(params.goal), np.asarray(params.start), np.asarray(params.amp))
    scale = (g - x0) + amp
    if np.any(np.abs(scale) < 1e-6):
        raise DemonstrationError("(goal - start) + amplitude is zero for some dimension; choose another amplitude")
    return (xdd / tau**2 - config.alpha_g * (config.beta_g * (g - x) - xd / tau)) / scale


def lwr_weights(config: dmp.DMPConfig, z, f_target, ridge: float = 1e-6):
    """One weighted least-squares fit per kernel: w_ik = sum psi_i z f_k / (sum psi_i z^2 + ridge); (N, K)."""
    psi = np.asarray(dmp.kernels(config, jnp.asarray(z, jnp.float32)[:, None]), np.float64)  # (Q, N)
    num = np.einsum("qn,q,qk->nk", psi, z, f_target)
    den = np.einsum("qn,q->n", psi, z**2) + ridge
    return num / den[:, None]


def fit(config: dmp.DMPConfig, demos, *, control_dt: float = 0.01, bandwidth: float | None = None,
        amp=None, ridge: float = 1e-9) -> dmp.DMPParams:
    """Fit a primitive to one or several demonstrations (each a (time, positions) pair or Demonstration).

    Every demonstration is resampled from its first to its last time stamp at ``control_dt``; the
    primitive's duration is the mean demonstration duration, start and goal the mean first and last
    positions. Returns :class:`mjx_ballcup.dmp.DMPParams` (float32).
    """
    if isinstance(demos, Demonstration) or (isinstance(demos, tuple) and len(demos) == 2
                                            and np.ndim(demos[0]) == 1):
        demos = [demos]
    if len(demos) == 0:
        raise DemonstrationError("no demonstrations given")
    demos = [validate(*d, num_dofs=config.num_dofs, name=f"demonstration {i}") for i, d in enumerate(demos)]
    durations = [d.time[-1] - d.time[0] for d in demos]
    if min(durations) < 5 * control_dt:
        raise DemonstrationError(f"too short: a demonstration lasts {min(durations):.4f} s, less than 5 control steps")
    duration = float(np.mean(durations))
    start = np.mean([d.positions[0] for d in demos], axis=0)
    goal = np.mean([d.positions[-1] for d in demos], axis=0)
    params = dmp.init_params(config, start, goal, duration, amp)
    zs, fs = [], []
    tau = float(params.tau)
    for d in demos:
        bw = bandwidth if bandwidth is not None else 2.5 * float(np.median(np.diff(d.time)))
        query = np.arange(d.time[0], d.time[-1] + 1e-9, control_dt)
        x, _, _ = local_derivatives(d.time, d.positions, query, bw)
        # velocities and accelerations as the semi-implicit Euler step of dmp.step sees them, so that the
        # fitted primitive replays the smoothed path exactly up to the regression error; the primitive
        # starts at rest (v_0 = 0), as a demonstration from a still hand does.
        v = np.concatenate([np.zeros((1, x.shape[1])), np.diff(x, axis=0) / (control_dt * tau)])
        vdot = np.diff(v, axis=0) / control_dt
        p = params._replace(start=jnp.asarray(x[0], jnp.float32), goal=jnp.asarray(x[-1], jnp.float32))
        fs.append(forcing_targets(config, p, x[:-1], tau * v[:-1], tau * vdot))
        zs.append(np.exp(-tau * config.alpha_h * (query[:-1] - d.time[0])))
    w = lwr_weights(config, np.concatenate(zs), np.concatenate(fs), ridge)
    return params._replace(w=jnp.asarray(w, jnp.float32))


def fit_coupled(config: coupling.CoupledConfig, time, cup_positions, ball_positions, **kwargs):
    """Bootstrapped imitation (paper §III-A): gbar on y = ball - cup first, then the cup primitive.

    Returns (CoupledWeights with kappa = delta = 0, Primitive).
    """
    cup_positions = np.asarray(cup_positions, np.float64)
    ball_positions = np.asarray(ball_positions, np.float64)
    if cup_positions.shape != ball_positions.shape:
        raise DemonstrationError(f"cup positions {cup_positions.shape} and ball positions "
                                 f"{ball_positions.shape} differ in shape")
    y_demo = validate(time, ball_positions - cup_positions, num_dofs=config.external_dims,
                      name="external variable (ball - cup)")
    ybar = fit(dataclasses.replace(config.dmp, num_dofs=config.external_dims), [y_demo],
               control_dt=config.control_dt, **kwargs)
    cup = fit(config.dmp, [(time, cup_positions)], control_dt=config.control_dt, **kwargs)
    primitive = coupling.Primitive(cup=cup._replace(w=jnp.zeros_like(cup.w)), ybar=ybar)
    return coupling.zero_coupling(config, cup.w), primitive
