"""Operational-space control of the cup (Khatib 1987; paper §IV-A uses "an operational-space law").

    tau = J^T Lambda (xdd_des - Jdot qdot) + h(q, qdot) + N^T tau_null,             clipped to the limits
    xdd_des = [a_cmd + Kp (x_d - x) + Kd (v_d - v) ;  Kp_rot e_rot - Kd_rot omega]
    Lambda = (J M^-1 J^T)^-1,  Jbar = M^-1 J^T Lambda,  N = I - Jbar J
    tau_null = M (Kp_null (q_home - q) - Kd_null qdot)                            (posture task)

J is the 6x7 cup Jacobian (3 translation rows, 3 rotation rows), M the arm's 7x7 block of the joint-space
inertia (the free ball does not couple into it), h the bias forces (Coriolis, centrifugal, gravity)
minus the passive joint damping. The orientation task holds the cup's frame at its home orientation
(upright). All of J, Jdot, M and h come from the MJX forward pass the physics step already runs
(``fwd_position`` then ``fwd_velocity``): nothing is computed twice. Jdot is exact (``mjx.jac_dot``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx
from mujoco.mjx._src import support as _mjx_support

from mjx_ballcup.env import NUM_ARM_DOFS, BallCup


class OSCGains(NamedTuple):
    """Traced gains of the operational-space law."""

    kp_pos: jax.Array | float = 900.0  # () 1/s^2, cup position stiffness
    kd_pos: jax.Array | float = 60.0  # () 1/s, cup velocity damping
    kp_rot: jax.Array | float = 900.0  # () 1/s^2, orientation stiffness
    kd_rot: jax.Array | float = 60.0  # () 1/s
    kp_null: jax.Array | float = 25.0  # () 1/s^2, posture stiffness in the null space
    kd_null: jax.Array | float = 10.0  # () 1/s
    reg: jax.Array | float = 1e-4  # () damping added to J M^-1 J^T before inversion (near singularities)


class CupTarget(NamedTuple):
    """Desired cup (frame origin) position, velocity and acceleration, world frame."""

    pos: jax.Array  # (3,)
    vel: jax.Array  # (3,)
    acc: jax.Array  # (3,)


class CupKinematics(NamedTuple):
    """What the law reads from an MJX data after ``fwd_position`` + ``fwd_velocity``."""

    pos: jax.Array  # (3,) cup site position
    rot: jax.Array  # (3, 3) cup site orientation
    vel: jax.Array  # (3,) linear velocity of the cup site
    omega: jax.Array  # (3,) angular velocity
    jac: jax.Array  # (6, 7) [translation; rotation] Jacobian w.r.t. the arm's joints
    jdot_qdot: jax.Array  # (6,) Jdot qdot
    mass: jax.Array  # (7, 7) arm joint-space inertia
    bias: jax.Array  # (7,) qfrc_bias - qfrc_passive on the arm's joints


def cup_kinematics(env: BallCup, m: mjx.Model, d: mjx.Data) -> CupKinematics:
    """Read the cup's kinematics and the arm's dynamics from ``d`` (positions and velocities computed)."""
    n = NUM_ARM_DOFS
    point = d.site_xpos[env.cup_site]
    jacp, jacr = mjx.jac(m, d, point, env.cup_body)  # (nv, 3) each
    jdp, jdr = _mjx_support.jac_dot(m, d, point, env.cup_body)
    jac = jnp.concatenate([jacp.T, jacr.T], axis=0)[:, :n]  # (6, 7)
    jdot = jnp.concatenate([jdp.T, jdr.T], axis=0)[:, :n]
    qd = d.qvel[:n]
    twist = jac @ qd
    return CupKinematics(
        pos=point,
        rot=d.site_xmat[env.cup_site],
        vel=twist[:3],
        omega=twist[3:],
        jac=jac,
        jdot_qdot=jdot @ qd,
        mass=mjx.full_m(m, d)[:n, :n],
        bias=(d.qfrc_bias - d.qfrc_passive)[:n],
    )


def orientation_error(rot: jax.Array, rot_des: jax.Array) -> jax.Array:
    """(3,) rotation vector-like error 0.5 * sum_i r_i x r_des_i (zero when aligned)."""
    return 0.5 * jnp.sum(jnp.cross(rot.T, rot_des.T), axis=0)


def osc_torque(env: BallCup, kin: CupKinematics, q: jax.Array, qd: jax.Array, target: CupTarget,
               gains: OSCGains = OSCGains()) -> jax.Array:
    """Joint torques (7,) for one arm; see the module docstring. q, qd: (7,) arm joint state."""
    acc_lin = target.acc + gains.kp_pos * (target.pos - kin.pos) + gains.kd_pos * (target.vel - kin.vel)
    acc_rot = gains.kp_rot * orientation_error(kin.rot, jnp.asarray(env.cup_home_rot)) - gains.kd_rot * kin.omega
    xdd = jnp.concatenate([acc_lin, acc_rot]) - kin.jdot_qdot
    chol = jax.scipy.linalg.cho_factor(kin.mass)
    minv_jt = jax.scipy.linalg.cho_solve(chol, kin.jac.T)  # (7, 6) M^-1 J^T
    lam_inv = kin.jac @ minv_jt + gains.reg * jnp.eye(6)
    lam = jnp.linalg.inv(lam_inv)  # (6, 6)
    jbar = minv_jt @ lam  # (7, 6) dynamically consistent pseudo-inverse
    task = kin.jac.T @ (lam @ xdd)
    posture = kin.mass @ (gains.kp_null * (jnp.asarray(env.arm_home) - q) - gains.kd_null * qd)
    null = posture - kin.jac.T @ (jbar.T @ posture)  # N^T tau_null
    tau = task + kin.bias + null
    lim = jnp.asarray(env.torque_limit)
    return jnp.clip(tau, -lim, lim)
