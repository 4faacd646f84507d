"""Perceptually coupled motor primitives (paper §II-B, the coupled forcing term after eq. 9).

    fhat_k(z, y, ybar) = sum_i psi_i(z) what_ik z
                       + sum_j psihat_j(z) ( kappa_jk . (y - ybar) + delta_jk . (ydot - ybardot) )

y is the external variable, here the ball's position relative to the cup (``ball - cup``, the paper uses
hand - ball), observed every control step; ybar, ybardot its expected course, produced by a second
primitive gbar on the same phase z (eq. 5), fitted to a nominal trajectory. psihat are M <= N normalised
Gaussian kernels of their own. (The paper prints ``delta (ybar - ybar)``; it is the velocity error.)
With kappa = delta = 0, or y = ybar, the coupled primitive is exactly the uncoupled one.

The learnable parameters are ``v = (what, kappa, delta)`` (:class:`CoupledWeights`); the rest of a
primitive (start, goal, amplitude, tau, and gbar) is fixed during learning (:class:`Primitive`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import dmp
from mjx_ballcup.types import EffectorTarget, Policy

GROUPS = ("w", "kappa", "delta")


@dataclasses.dataclass(frozen=True)
class CoupledConfig:
    """Static structure of a coupled primitive."""

    dmp: dmp.DMPConfig = dmp.DMPConfig()
    num_coupling_kernels: int = 11  # M
    external_dims: int = 3  # dimension of y
    control_dt: float = 0.01
    substeps: int = 1

    def __post_init__(self):
        if not 1 <= self.num_coupling_kernels <= self.dmp.num_kernels:
            raise ValueError(f"need 1 <= M <= N, got M={self.num_coupling_kernels}, N={self.dmp.num_kernels}")

    @property
    def coupling_dmp(self) -> dmp.DMPConfig:
        """The kernel layout of the coupling kernels psihat (same phase, M kernels)."""
        return dataclasses.replace(self.dmp, num_kernels=max(2, self.num_coupling_kernels))

    def coupling_kernels(self, z):
        if self.num_coupling_kernels == 1:
            return jnp.ones((1,), jnp.float32)
        return dmp.kernels(self.coupling_dmp, z)


class CoupledWeights(NamedTuple):
    """The learnable vector v = [what, kappa, delta] as a pytree with named groups."""

    w: jax.Array  # (N, K)
    kappa: jax.Array  # (M, K, Dy) position coupling
    delta: jax.Array  # (M, K, Dy) velocity coupling


class Primitive(NamedTuple):
    """Everything of a coupled primitive that is not learned by PoWER."""

    cup: dmp.DMPParams  # start, goal, amp, tau of the cup primitive (its w is replaced by CoupledWeights.w)
    ybar: dmp.DMPParams  # gbar: the expected course of y (eq. 5)


class PolicyParams(NamedTuple):
    weights: CoupledWeights
    primitive: Primitive


class CoupledState(NamedTuple):
    cup: dmp.DMPState
    ybar: dmp.DMPState


def zero_coupling(config: CoupledConfig, w) -> CoupledWeights:
    shape = (config.num_coupling_kernels, config.dmp.num_dofs, config.external_dims)
    return CoupledWeights(w=jnp.asarray(w, jnp.float32), kappa=jnp.zeros(shape, jnp.float32),
                          delta=jnp.zeros(shape, jnp.float32))


def with_kernels(config: CoupledConfig, weights: CoupledWeights) -> CoupledWeights:
    """``weights`` on ``config``'s number of coupling kernels M. A coupling equal on all of its kernels (the PD
    coupling without an onset, or none) is the same function of the phase for any M, the kernels being normalised
    (up to float32 rounding of their sum): it is repeated on M kernels. Any other coupling raises ValueError."""
    m = config.num_coupling_kernels
    if weights.kappa.shape[0] == m:
        return weights
    kappa, delta = np.asarray(weights.kappa), np.asarray(weights.delta)
    if not (np.all(kappa == kappa[:1]) and np.all(delta == delta[:1])):
        raise ValueError(f"a coupling on {kappa.shape[0]} kernels that differs between them has no equal on {m}: "
                         "only one equal on all of its kernels (as the PD coupling without an onset) carries over")
    rep = lambda g: jnp.broadcast_to(jnp.asarray(g[:1], jnp.float32), (m, *g.shape[1:]))  # noqa: E731
    return weights._replace(kappa=rep(kappa), delta=rep(delta))


def coupling_term(config: CoupledConfig, weights: CoupledWeights, z, y, ybar, ydot, ybardot):
    """sum_j psihat_j(z) (kappa_jk . (y - ybar) + delta_jk . (ydot - ybardot)), shape (K,)."""
    psi = config.coupling_kernels(z)  # (M,)
    gain_p = jnp.einsum("j,jkd->kd", psi, weights.kappa)
    gain_d = jnp.einsum("j,jkd->kd", psi, weights.delta)
    return gain_p @ (y - ybar) + gain_d @ (ydot - ybardot)


def coupled_forcing(config: CoupledConfig, weights: CoupledWeights, z, y, ybar, ydot, ybardot):
    """fhat(z, y, ybar), shape (K,)."""
    return dmp.forcing(config.dmp, weights.w, z) + coupling_term(config, weights, z, y, ybar, ydot, ybardot)


def init_state(primitive: Primitive) -> CoupledState:
    return CoupledState(cup=dmp.init_state(primitive.cup), ybar=dmp.init_state(primitive.ybar))


def step(config: CoupledConfig, params: PolicyParams, state: CoupledState, y, ydot):
    """One control step of the coupled primitive given the observed y, ydot (Dy,) each.

    Returns (new state, CupTarget at the start of the step).
    """
    prim = params.primitive
    cup_params = prim.cup._replace(w=params.weights.w)
    z = dmp.phase(config.dmp, cup_params.tau, state.cup.t)
    ybar, ybardot = state.ybar.x, prim.ybar.tau * state.ybar.v
    extra = coupling_term(config, params.weights, z, y, ybar, ydot, ybardot)
    cup, (pos, vel, acc) = dmp.step(config.dmp, cup_params, state.cup, config.control_dt, extra, config.substeps)
    ybar_state, _ = dmp.step(config.dmp, prim.ybar, state.ybar, config.control_dt, 0.0, config.substeps)
    return CoupledState(cup=cup, ybar=ybar_state), EffectorTarget(pos, vel, acc)


def make_policy(config: CoupledConfig, external_fn) -> Policy:
    """The coupled primitive as a rollout policy; params: :class:`PolicyParams`.

    ``external_fn(obs) -> (y, ydot)`` reads the external variable from the task's observation (for
    Ball-in-a-Cup :func:`mjx_ballcup.env.external_variable`, ball - cup).
    """

    def init_fn(params: PolicyParams, obs):
        return init_state(params.primitive)

    def step_fn(state, obs, params: PolicyParams):
        y, ydot = external_fn(obs)
        return step(config, params, state, y, ydot)

    return Policy(init_fn=init_fn, step_fn=step_fn)


def hand_tuned(config: CoupledConfig, primitive: Primitive, w, *, kp=20.0, kd=4.0, t_on=0.0) -> CoupledWeights:
    """The PD coupling: a proportional-derivative correction of the ball's deviation from its expected course.

    The cup's acceleration along axis k is corrected by ``kp_k (y_k - ybar_k) + kd_k (ydot_k - ybardot_k)`` in
    m/s^2 per m and per m/s, on the coupling kernels whose centres lie after ``t_on`` seconds (the normalised
    kernels keep the last one active after the movement). ``kp`` and ``kd`` are a number (the x and y axes; z
    is not coupled: the paper's hand-tuned coupling) or one gain per axis (x, y, z). The gains are converted
    through eq. 6: the coupling term enters the cup's acceleration as ``tau^2 ((g - x0) + a) fhat``.

    Traceable in every gain (a search over gains is a vmap, :mod:`mjx_ballcup.tuning`).
    """
    weights = zero_coupling(config, w)
    dims = min(3, config.dmp.num_dofs, config.external_dims)

    def per_axis(g):
        g = jnp.asarray(g, jnp.float32)
        if g.ndim == 0:
            return jnp.zeros((dims,), jnp.float32).at[: min(2, dims)].set(g)
        if g.shape != (dims,):
            raise ValueError(f"a PD gain is a number or one per axis ({dims},), got shape {g.shape}")
        return g

    cdmp = config.coupling_dmp
    centers, _ = cdmp.centers_widths()
    tau = primitive.cup.tau
    center_times = -jnp.log(jnp.asarray(centers[: config.num_coupling_kernels])) / (cdmp.alpha_h * tau)
    active = (center_times >= t_on).astype(jnp.float32)  # (M,)
    scale = tau**2 * ((primitive.cup.goal - primitive.cup.start) + primitive.cup.amp)  # (K,)
    k, dy = config.dmp.num_dofs, config.external_dims

    def gain(g):  # (M, K, Dy): gain g_k on (y_k - ybar_k) for axis k, over the active kernels, through eq. 6
        diag = jnp.zeros((dy,), jnp.float32).at[:dims].set(per_axis(g))
        return active[:, None, None] * (jnp.eye(k, dy, dtype=jnp.float32) * diag[None, :] / scale[:, None])[None]

    return weights._replace(kappa=gain(kp), delta=gain(kd))


def parameter_log_basis(config: CoupledConfig, primitive: Primitive, horizon: int) -> jax.Array:
    """log W_j(t) (horizon, D) for the time-varying PoWER update, in the order of :func:`flatten`.

    Each weight w_ik acts through the forcing kernel psi_i, each kappa_jkd and delta_jkd through the coupling
    kernel psihat_j; W is the diagonal of phi phi^T / phi^T phi of those kernels at control step t
    (phase z(t) of the cup primitive's tau), see :func:`mjx_ballcup.dmp.kernel_log_basis`.
    """
    t = jnp.arange(horizon, dtype=jnp.float32) * config.control_dt
    z = dmp.phase(config.dmp, primitive.cup.tau, t)
    lw = dmp.kernel_log_basis(jax.vmap(lambda zz: dmp.log_kernels(config.dmp, zz))(z))  # (T, N)
    if config.num_coupling_kernels == 1:
        lc = jnp.zeros((horizon, 1), jnp.float32)
    else:
        lc = dmp.kernel_log_basis(jax.vmap(lambda zz: dmp.log_kernels(config.coupling_dmp, zz))(z))
    k, dy = config.dmp.num_dofs, config.external_dims
    w_part = jnp.broadcast_to(lw[:, :, None], (horizon, config.dmp.num_kernels, k))
    c_part = jnp.broadcast_to(lc[:, :, None, None], (horizon, config.num_coupling_kernels, k, dy))
    return jnp.concatenate([w_part.reshape(horizon, -1), c_part.reshape(horizon, -1),
                            c_part.reshape(horizon, -1)], axis=1)


def flatten(weights: CoupledWeights):
    """Flat-vector view: (vector (D,), unflatten function, group index per entry (D,) int)."""
    vec, unravel = jax.flatten_util.ravel_pytree(weights)
    group = np.concatenate([np.full(np.size(getattr(weights, g)), i) for i, g in enumerate(GROUPS)])
    return vec, unravel, group
