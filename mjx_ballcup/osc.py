"""Operational-space control of the cup (Khatib 1987; paper §IV-A uses "an operational-space law").

    tau = J^T Lambda (xdd_des - Jdot qdot) + h(q, qdot) + N^T tau_null,             clipped to the limits
    xdd_des = [a_cmd + Kp (x_d - x) + Kd (v_d - v) ;  Kp_rot e_rot - Kd_rot omega]
    Lambda = (J M^-1 J^T)^-1,  Jbar = M^-1 J^T Lambda,  N = I - Jbar J
    tau_null = M (Kp_null (q_home - q) - Kd_null qdot)                            (posture task)

J is the 6x7 cup Jacobian (3 translation rows, 3 rotation rows), M the arm's 7x7 block of the joint-space
inertia (the free ball does not couple into it), h the bias forces (Coriolis, centrifugal, gravity)
minus the passive joint damping. The orientation task holds the cup's frame at its home orientation
(upright). All of J, Jdot, M and h come from the physics backend's forward pass that the step already
runs (:class:`mjx_ballcup.types.ArmKinematics`; for MJX ``fwd_position`` then ``fwd_velocity``, Jdot exact
from ``jac_dot``): nothing is computed twice. The law knows the arm only through :class:`mjx_ballcup.types.Arm`
(home posture, home orientation, torque limits), not the task.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mjx_ballcup.types import Arm, ArmKinematics, EffectorTarget

CupTarget = EffectorTarget  # the effector of this project is the cup


class OSCGains(NamedTuple):
    """Traced gains of the operational-space law."""

    kp_pos: jax.Array | float = 900.0  # () 1/s^2, cup position stiffness
    kd_pos: jax.Array | float = 60.0  # () 1/s, cup velocity damping
    kp_rot: jax.Array | float = 900.0  # () 1/s^2, orientation stiffness
    kd_rot: jax.Array | float = 60.0  # () 1/s
    kp_null: jax.Array | float = 25.0  # () 1/s^2, posture stiffness in the null space
    kd_null: jax.Array | float = 10.0  # () 1/s
    reg: jax.Array | float = 1e-4  # () damping added to J M^-1 J^T before inversion (near singularities)


def orientation_error(rot: jax.Array, rot_des: jax.Array) -> jax.Array:
    """(3,) rotation vector-like error 0.5 * sum_i r_i x r_des_i (zero when aligned)."""
    return 0.5 * jnp.sum(jnp.cross(rot.T, rot_des.T), axis=0)


def cholesky(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a small symmetric positive definite matrix, in elementwise operations.

    Written out column by column for the arm's 7x7 inertia and the 6x6 task-space matrix: under ``vmap`` every step
    is one batched elementwise operation, while XLA's CPU ``cholesky`` and triangular solves loop over the batch
    calling LAPACK once per matrix (``benchmarks/NOTES.md``: the law took 1.3 ms per control step at batch 256 with
    ``cho_solve`` and ``inv``, 0.5 ms like this). A matrix that is not positive definite gives NaN, as LAPACK's.
    """
    n = a.shape[-1]
    idx = jnp.arange(n)
    cols = []
    for j in range(n):
        v = a[:, j]
        for k in range(j):
            v = v - cols[k] * cols[k][j]
        cols.append(jnp.where(idx >= j, v / jnp.sqrt(v[j]), 0.0))
    return jnp.stack(cols, axis=1)


def cho_solve(low: jax.Array, b: jax.Array) -> jax.Array:
    """Solve ``(L L^T) x = b`` for ``x`` (n, k) given the lower factor ``L`` (n, n): forward then back substitution,
    elementwise like :func:`cholesky`."""
    n = low.shape[0]
    y = []
    for i in range(n):
        r = b[i]
        for k in range(i):
            r = r - low[i, k] * y[k]
        y.append(r / low[i, i])
    x = [None] * n
    for i in reversed(range(n)):
        r = y[i]
        for k in range(i + 1, n):
            r = r - low[k, i] * x[k]
        x[i] = r / low[i, i]
    return jnp.stack(x)


def _mm(a, b):
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)  # a @ b, elementwise (a batched dot is slower here)


def _mv(a, v):
    return jnp.sum(a * v[None, :], axis=1)  # a @ v


def osc_torque(arm: Arm, kin: ArmKinematics, target: EffectorTarget, gains: OSCGains = OSCGains()) -> jax.Array:
    """Joint torques (n,) for one arm; see the module docstring.

    Lambda is never formed: with C the Cholesky factor of ``J M^-1 J^T + reg I``, the task force is
    ``J^T Lambda xdd`` and the null-space term ``J^T Jbar^T tau_null = J^T Lambda (M^-1 J^T)^T tau_null``, both from
    one two-column solve (Lambda is symmetric).
    """
    q, qd = kin.q, kin.qd
    acc_lin = target.acc + gains.kp_pos * (target.pos - kin.pos) + gains.kd_pos * (target.vel - kin.vel)
    acc_rot = gains.kp_rot * orientation_error(kin.rot, jnp.asarray(arm.home_rot)) - gains.kd_rot * kin.omega
    xdd = jnp.concatenate([acc_lin, acc_rot]) - kin.jdot_qdot
    jac, mass = kin.jac, kin.mass
    minv_jt = cho_solve(cholesky(mass), jac.T)  # (n, 6) M^-1 J^T
    lam_inv = _mm(jac, minv_jt) + gains.reg * jnp.eye(6)
    posture = _mv(mass, gains.kp_null * (jnp.asarray(arm.home_q) - q) - gains.kd_null * qd)
    forces = cho_solve(cholesky(lam_inv), jnp.stack([xdd, _mv(minv_jt.T, posture)], axis=1))  # Lambda [xdd, .]
    joint = _mm(jac.T, forces)  # (n, 2)
    tau = joint[:, 0] + kin.bias + posture - joint[:, 1]  # task + bias + N^T tau_null
    lim = jnp.asarray(arm.torque_limit)
    return jnp.clip(tau, -lim, lim)
