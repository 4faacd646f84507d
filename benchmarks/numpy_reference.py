"""The plain reference a user would write without this project: C MuJoCo stepped from Python, with the
same operational-space law in NumPy (mj_step1 -> OSC -> mj_step2, then the remaining substeps)."""

from __future__ import annotations

import mujoco
import numpy as np


def osc_numpy(env, m, d, target_pos, target_vel, target_acc, gains):
    """The law of mjx_ballcup.osc in NumPy on C MuJoCo's own Jacobians, Jdot, mass matrix and bias."""
    n = 7
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, env.cup_site)
    jdp, jdr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    point = d.site_xpos[env.cup_site]
    mujoco.mj_jacDot(m, d, jdp, jdr, point, env.cup_body)
    jac = np.vstack([jp, jr])[:, :n]
    jdot = np.vstack([jdp, jdr])[:, :n]
    mass = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, mass)
    mass = mass[:n, :n]
    q, qd = d.qpos[:n], d.qvel[:n]
    twist = jac @ qd
    rot = d.site_xmat[env.cup_site].reshape(3, 3)
    rot_des = env.cup_home_rot.astype(np.float64)
    e_rot = 0.5 * np.sum(np.cross(rot.T, rot_des.T), axis=0)
    acc_lin = target_acc + gains.kp_pos * (target_pos - point) + gains.kd_pos * (target_vel - twist[:3])
    acc_rot = gains.kp_rot * e_rot - gains.kd_rot * twist[3:]
    xdd = np.r_[acc_lin, acc_rot] - jdot @ qd
    minv_jt = np.linalg.solve(mass, jac.T)
    lam = np.linalg.inv(jac @ minv_jt + gains.reg * np.eye(6))
    jbar = minv_jt @ lam
    posture = mass @ (gains.kp_null * (env.arm_home - q) - gains.kd_null * qd)
    tau = jac.T @ (lam @ xdd) + (d.qfrc_bias - d.qfrc_passive)[:n] + posture - jac.T @ (jbar.T @ posture)
    return np.clip(tau, -env.torque_limit, env.torque_limit)


def closed_loop_rollout(env, qpos, qvel, target_fn, horizon, substeps, gains):
    """One closed-loop rollout; target_fn(t) -> (pos, vel, acc). Returns cup and ball positions (T, 3)."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    d.qvel[:] = qvel
    cup, ball = np.zeros((horizon, 3)), np.zeros((horizon, 3))
    for k in range(horizon):
        mujoco.mj_step1(m, d)
        cup[k] = d.site_xpos[env.cup_site]
        ball[k] = d.site_xpos[env.ball_site]
        d.ctrl[:] = osc_numpy(env, m, d, *target_fn(d.time), gains)
        mujoco.mj_step2(m, d)
        for _ in range(substeps - 1):
            mujoco.mj_step(m, d)
    return cup, ball
