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


def osc_torque(arm: Arm, kin: ArmKinematics, target: EffectorTarget, gains: OSCGains = OSCGains()) -> jax.Array:
    """Joint torques (n,) for one arm; see the module docstring."""
    q, qd = kin.q, kin.qd
    acc_lin = target.acc + gains.kp_pos * (target.pos - kin.pos) + gains.kd_pos * (target.vel - kin.vel)
    acc_rot = gains.kp_rot * orientation_error(kin.rot, jnp.asarray(arm.home_rot)) - gains.kd_rot * kin.omega
    xdd = jnp.concatenate([acc_lin, acc_rot]) - kin.jdot_qdot
    chol = jax.scipy.linalg.cho_factor(kin.mass)
    minv_jt = jax.scipy.linalg.cho_solve(chol, kin.jac.T)  # (n, 6) M^-1 J^T
    lam_inv = kin.jac @ minv_jt + gains.reg * jnp.eye(6)
    lam = jnp.linalg.inv(lam_inv)  # (6, 6)
    jbar = minv_jt @ lam  # (n, 6) dynamically consistent pseudo-inverse
    task = kin.jac.T @ (lam @ xdd)
    posture = kin.mass @ (gains.kp_null * (jnp.asarray(arm.home_q) - q) - gains.kd_null * qd)
    null = posture - kin.jac.T @ (jbar.T @ posture)  # N^T tau_null
    tau = task + kin.bias + null
    lim = jnp.asarray(arm.torque_limit)
    return jnp.clip(tau, -lim, lim)
