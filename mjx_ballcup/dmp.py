"""Discrete dynamic-systems motor primitives (paper §II-B, eqs. 6-9; Ijspeert, Nakanishi & Schaal).

Notation, fixed once for the package:

    canonical system      zdot = -tau alpha_h z,  z(0) = 1      =>  z(t) = exp(-tau alpha_h t)
    transformed system    vdot_k = tau alpha_g (beta_g (g_k - x_k) - v_k) + tau ((g_k - x0_k) + a_k) f_k   (6)
                          xdot_k = tau v_k                                                                 (7)
    forcing term          f_k(z) = sum_i psi_i(z) w_ik z                                                   (8)
    kernels               psi_i(z) = exp(-h_i (z - c_i)^2) / sum_j exp(-h_j (z - c_j)^2)                   (9)

k indexes the K degrees of freedom (here the cup's x, y, z), i the N kernels; g is the goal (the paper's
t_k), x0 the start, a the amplitude modifier. The paper's eq. 6 prints ``- z`` inside the bracket; the
formulation it cites has the velocity there, and so does this module. Position is x, velocity
xdot = tau v, acceleration xddot = tau vdot. tau = 1 / duration: the phase falls to exp(-alpha_h) at the
end of the demonstrated movement.

Integration is semi-implicit Euler at the control rate (optionally with substeps): v first, then x with
the new v. The same step is used open loop (:func:`integrate`) and closed loop by the rollout engine.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class DMPConfig:
    """Static structure of a primitive: sizes and the kernel layout (hashable)."""

    num_kernels: int = 91  # N; the paper found 91 best for its 1.5 s movement
    num_dofs: int = 3  # K
    alpha_h: float = float(np.log(100.0))  # phase decays to 0.01 at the end of the movement
    alpha_g: float = 25.0
    beta_g: float = 6.25  # critically damped: beta_g = alpha_g / 4
    overlap: float = 0.2  # a kernel's height at its neighbours' centres (narrow: LWR fits locally)

    def __post_init__(self):
        if self.num_kernels < 2:
            raise ValueError(f"num_kernels must be >= 2, got {self.num_kernels}")
        if self.num_dofs < 1:
            raise ValueError(f"num_dofs must be >= 1, got {self.num_dofs}")
        if not (self.alpha_h > 0 and self.alpha_g > 0 and self.beta_g > 0 and 0 < self.overlap < 1):
            raise ValueError("alpha_h, alpha_g, beta_g must be positive and overlap in (0, 1)")

    def centers_widths(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres evenly spaced in normalised time over [0, 1] (so in phase exp(-alpha_h s)), widths such
        that neighbouring kernels cross at ``overlap``."""
        s = np.linspace(0.0, 1.0, self.num_kernels)
        c = np.exp(-self.alpha_h * s)
        gaps = np.abs(np.diff(c))
        gaps = np.r_[gaps, gaps[-1]]
        h = -np.log(self.overlap) / gaps**2
        return c.astype(np.float32), h.astype(np.float32)


class DMPParams(NamedTuple):
    """Numbers of one primitive (traced)."""

    w: jax.Array  # (N, K) forcing weights
    start: jax.Array  # (K,) x0
    goal: jax.Array  # (K,) g
    amp: jax.Array  # (K,) amplitude modifier a
    tau: jax.Array  # () 1 / duration of the movement, 1/s


class DMPState(NamedTuple):
    x: jax.Array  # (K,) position
    v: jax.Array  # (K,) scaled velocity (xdot = tau v)
    t: jax.Array  # () time since the start, s


def init_params(config: DMPConfig, start, goal, duration: float, amp=None) -> DMPParams:
    """A primitive with zero weights from ``start`` to ``goal`` over ``duration`` seconds."""
    start = jnp.asarray(start, jnp.float32)
    goal = jnp.asarray(goal, jnp.float32)
    if start.shape != (config.num_dofs,) or goal.shape != (config.num_dofs,):
        raise ValueError(f"start and goal must have shape ({config.num_dofs},), got {start.shape}, {goal.shape}")
    if not duration > 0:
        raise ValueError(f"duration must be positive, got {duration}")
    amp = jnp.ones(config.num_dofs, jnp.float32) if amp is None else jnp.asarray(amp, jnp.float32)
    return DMPParams(w=jnp.zeros((config.num_kernels, config.num_dofs), jnp.float32), start=start, goal=goal,
                     amp=amp, tau=jnp.asarray(1.0 / duration, jnp.float32))


def phase(config: DMPConfig, tau, t):
    """Closed-form canonical system z(t) = exp(-tau alpha_h t)."""
    return jnp.exp(-tau * config.alpha_h * t)


def kernels(config: DMPConfig, z, centers=None, widths=None):
    """Normalised Gaussian kernel activations psi(z), shape (N,) (eq. 9)."""
    if centers is None:
        centers, widths = config.centers_widths()
    logits = -jnp.asarray(widths) * (z - jnp.asarray(centers)) ** 2
    return jax.nn.softmax(logits)


def log_kernels(config: DMPConfig, z):
    """log psi(z) of :func:`kernels`, finite also where psi underflows."""
    centers, widths = config.centers_widths()
    return jax.nn.log_softmax(-jnp.asarray(widths) * (z - jnp.asarray(centers)) ** 2)


def forcing(config: DMPConfig, w, z):
    """f(z) = sum_i psi_i(z) w_i z, shape (K,) (eq. 8)."""
    return (kernels(config, z) @ w) * z


def acceleration(config: DMPConfig, params: DMPParams, state: DMPState, f):
    """vdot of eq. 6 for a given forcing value f (K,)."""
    p = params
    spring = config.alpha_g * (config.beta_g * (p.goal - state.x) - state.v)
    return p.tau * spring + p.tau * ((p.goal - p.start) + p.amp) * f


def init_state(params: DMPParams) -> DMPState:
    return DMPState(x=params.start, v=jnp.zeros_like(params.start), t=jnp.zeros((), params.start.dtype))


def step(config: DMPConfig, params: DMPParams, state: DMPState, dt: float, extra_forcing=0.0,
         substeps: int = 1):
    """Advance one control step of length dt (semi-implicit Euler, ``substeps`` inner steps).

    ``extra_forcing`` (K,) is added to f for the whole step (the perceptual coupling term).
    Returns (new state, (pos, vel, acc) at the start of the step), pos/vel/acc each (K,).
    """
    h = dt / substeps

    def inner(s, _):
        z = phase(config, params.tau, s.t)
        vdot = acceleration(config, params, s, forcing(config, params.w, z) + extra_forcing)
        v = s.v + h * vdot
        x = s.x + h * params.tau * v
        return DMPState(x=x, v=v, t=s.t + h), vdot

    new, vdots = jax.lax.scan(inner, state, None, length=substeps)
    return new, (state.x, params.tau * state.v, params.tau * vdots[0])


def integrate(config: DMPConfig, params: DMPParams, dt: float, num_steps: int, substeps: int = 1):
    """Open-loop trajectory: positions, velocities, accelerations at t = 0, dt, ..., each (num_steps, K)."""

    def body(s, _):
        s, out = step(config, params, s, dt, substeps=substeps)
        return s, out

    _, (x, xd, xdd) = jax.lax.scan(body, init_state(params), None, length=num_steps)
    return x, xd, xdd


def kernel_log_basis(log_phi) -> jax.Array:
    """log W_j(t) = log(phi_j(t)^2 / sum_k phi_k(t)^2), the diagonal of phi phi^T / phi^T phi, from the log
    of the kernel activations phi (T, N) (any common factor of phi, such as the phase z, cancels): how much
    parameter j acts at step t, for PoWER's time-varying update."""
    log_phi = jnp.asarray(log_phi, jnp.float32)
    return 2.0 * log_phi - jax.nn.logsumexp(2.0 * log_phi, axis=-1, keepdims=True)
