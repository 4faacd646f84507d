"""An independent reference, the plain loop a user would write without this project: C MuJoCo stepped from Python, with the
same coupled motor primitive and operational-space law in NumPy (float64), one rollout at a time.

Per control step (100 Hz): mj_step1 (kinematics, velocities) -> observe the cup and ball -> coupled DMP
step -> OSC torque on C MuJoCo's own Jacobians, Jdot, mass matrix and bias -> mj_step2, then the
remaining physics substeps with mj_step. The equations are those of mjx_ballcup.dmp / coupling / osc,
written again here from their docstrings (not by calling the package's JAX code).
"""

from __future__ import annotations

import mujoco
import numpy as np


def arm_kinematics_c(env, m, d, n: int = 7) -> dict:
    """What the law reads, from C MuJoCo's own functions at ``d`` (positions and velocities computed), float64:
    the cup's pos, rot, vel, omega, the (6, n) Jacobian (mj_jacSite), Jdot qdot (mj_jacDot), the arm's mass matrix
    (mj_fullM), bias minus passive forces, q, qd: the fields of :class:`mjx_ballcup.types.ArmKinematics`."""
    jp, jr, jdp, jdr = (np.zeros((3, m.nv)) for _ in range(4))
    point = d.site_xpos[env.cup_site].copy()
    mujoco.mj_jacSite(m, d, jp, jr, env.cup_site)
    mujoco.mj_jacDot(m, d, jdp, jdr, point, env.cup_body)
    mass = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, mass)
    jac, qd = np.vstack([jp, jr])[:, :n], d.qvel[:n].copy()
    twist = jac @ qd
    return dict(pos=point, rot=d.site_xmat[env.cup_site].reshape(3, 3).copy(), vel=twist[:3], omega=twist[3:],
                jac=jac, jdot_qdot=np.vstack([jdp, jdr])[:, :n] @ qd, mass=mass[:n, :n],
                bias=(d.qfrc_bias - d.qfrc_passive)[:n].copy(), q=d.qpos[:n].copy(), qd=qd)


def osc_numpy(env, m, d, target_pos, target_vel, target_acc, gains, clip: bool = True):
    """The law of mjx_ballcup.osc in NumPy on C MuJoCo's own Jacobians, Jdot, mass matrix and bias (``clip``: to the
    torque limits, as the law does)."""
    k = arm_kinematics_c(env, m, d)
    jac, mass, q, qd, point = k["jac"], k["mass"], k["q"], k["qd"], k["pos"]
    twist = np.r_[k["vel"], k["omega"]]
    rot = k["rot"]
    rot_des = env.cup_home_rot.astype(np.float64)
    e_rot = 0.5 * np.sum(np.cross(rot.T, rot_des.T), axis=0)
    acc_lin = target_acc + gains.kp_pos * (target_pos - point) + gains.kd_pos * (target_vel - twist[:3])
    acc_rot = gains.kp_rot * e_rot - gains.kd_rot * twist[3:]
    xdd = np.r_[acc_lin, acc_rot] - k["jdot_qdot"]
    minv_jt = np.linalg.solve(mass, jac.T)
    lam = np.linalg.inv(jac @ minv_jt + gains.reg * np.eye(6))
    jbar = minv_jt @ lam
    posture = mass @ (gains.kp_null * (env.arm_home - q) - gains.kd_null * qd)
    tau = jac.T @ (lam @ xdd) + k["bias"] + posture - jac.T @ (jbar.T @ posture)
    return np.clip(tau, -env.torque_limit, env.torque_limit) if clip else tau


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


class CoupledPrimitiveNP:
    """The perceptually coupled DMP of mjx_ballcup.coupling in NumPy (semi-implicit Euler, float64).

    Built from a :class:`mjx_ballcup.coupling.CoupledConfig` and ``PolicyParams`` (converted once).
    """

    def __init__(self, coupled, params):
        f = lambda a: np.asarray(a, np.float64)  # noqa: E731
        cfg = coupled.dmp
        self.alpha_h, self.alpha_g, self.beta_g = cfg.alpha_h, cfg.alpha_g, cfg.beta_g
        self.c, self.h = (f(a) for a in cfg.centers_widths())
        self.m = coupled.num_coupling_kernels
        self.cc, self.ch = (f(a) for a in coupled.coupling_dmp.centers_widths())
        self.dt, self.substeps = coupled.control_dt, coupled.substeps
        wts, prim = params.weights, params.primitive
        self.w, self.kappa, self.delta = f(wts.w), f(wts.kappa), f(wts.delta)
        self.cup = dict(start=f(prim.cup.start), goal=f(prim.cup.goal), amp=f(prim.cup.amp), tau=float(prim.cup.tau))
        self.ybar = dict(
            start=f(prim.ybar.start),
            goal=f(prim.ybar.goal),
            amp=f(prim.ybar.amp),
            tau=float(prim.ybar.tau),
            w=f(prim.ybar.w),
        )

    @staticmethod
    def _kernels(z, c, h):
        logits = -h * (z - c) ** 2
        e = np.exp(logits - logits.max())
        return e / e.sum()

    def _step(self, p, w, x, v, t, extra):
        h = self.dt / self.substeps
        vdot0 = None
        for _ in range(self.substeps):
            z = np.exp(-p["tau"] * self.alpha_h * t)
            fz = (self._kernels(z, self.c, self.h) @ w) * z + extra
            vdot = (
                p["tau"] * self.alpha_g * (self.beta_g * (p["goal"] - x) - v)
                + p["tau"] * ((p["goal"] - p["start"]) + p["amp"]) * fz
            )
            vdot0 = vdot if vdot0 is None else vdot0
            v = v + h * vdot
            x = x + h * p["tau"] * v
            t = t + h
        return x, v, t, vdot0

    def reset(self):
        self.x, self.v, self.t = self.cup["start"].copy(), np.zeros(3), 0.0
        self.yx, self.yv, self.yt = self.ybar["start"].copy(), np.zeros(self.ybar["start"].shape), 0.0

    def step(self, y, ydot):
        """Target (pos, vel, acc) at the start of this control step, given y = ball - cup and its velocity."""
        z = np.exp(-self.cup["tau"] * self.alpha_h * self.t)
        psi = np.ones(1) if self.m == 1 else self._kernels(z, self.cc, self.ch)
        ybar, ybardot = self.yx, self.ybar["tau"] * self.yv
        extra = np.einsum("j,jkd->kd", psi, self.kappa) @ (y - ybar) + np.einsum("j,jkd->kd", psi, self.delta) @ (
            ydot - ybardot
        )
        pos, vel = self.x.copy(), self.cup["tau"] * self.v
        self.x, self.v, self.t, vdot = self._step(self.cup, self.w, self.x, self.v, self.t, extra)
        self.yx, self.yv, self.yt, _ = self._step(self.ybar, self.ybar["w"], self.yx, self.yv, self.yt, 0.0)
        return pos, vel, self.cup["tau"] * vdot


def coupled_rollout(env, primitive: CoupledPrimitiveNP, qpos, qvel, horizon, substeps, gains, *, model=None,
                    full: bool = False):
    """One closed-loop rollout of the coupled primitive. Returns cup and ball positions (T, 3).

    ``model``: another C model of the same task (e.g. with a converged solver); ``full``: return a dict with also
    the cup's rotation (T, 3, 3), the ball's velocity (T, 3), the commanded cup position (T, 3) and the applied
    torques (T, nu) (what the task's success and its absurd-rollout flag need).
    """
    m = env.mj_model if model is None else model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    d.qvel[:] = qvel
    primitive.reset()
    cup, ball = np.zeros((horizon, 3)), np.zeros((horizon, 3))
    cup_rot, ball_vel = np.zeros((horizon, 3, 3)), np.zeros((horizon, 3))
    target_pos, torque = np.zeros((horizon, 3)), np.zeros((horizon, m.nu))
    jp = np.zeros((3, m.nv))
    b = env.ball_dof
    for k in range(horizon):
        mujoco.mj_step1(m, d)
        cup[k] = d.site_xpos[env.cup_site]
        ball[k] = d.site_xpos[env.ball_site]
        cup_rot[k] = d.site_xmat[env.cup_site].reshape(3, 3)
        ball_vel[k] = d.qvel[b : b + 3]
        mujoco.mj_jacSite(m, d, jp, None, env.cup_site)
        cup_vel = jp[:, :7] @ d.qvel[:7]
        target = primitive.step(ball[k] - cup[k], d.qvel[b : b + 3] - cup_vel)
        d.ctrl[:] = osc_numpy(env, m, d, *target, gains)
        target_pos[k], torque[k] = target[0], d.ctrl
        mujoco.mj_step2(m, d)
        for _ in range(substeps - 1):
            mujoco.mj_step(m, d)
    if full:
        return dict(cup_pos=cup, cup_rot=cup_rot, ball_pos=ball, ball_vel=ball_vel, target_pos=target_pos,
                    torque=torque)
    return cup, ball
