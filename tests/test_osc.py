"""The operational-space law against the same equations in NumPy float64 (np.linalg.solve / inv), on C MuJoCo's own
Jacobians, mass matrix and bias at random arm states, and its small Cholesky helpers against NumPy's."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_ballcup import osc
from mjx_ballcup.types import Arm, ArmKinematics


def spd(rng, n, cond):
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (q * np.geomspace(1.0, 1.0 / cond, n)) @ q.T


@pytest.mark.parametrize("n", [6, 7])
def test_cholesky_and_solve_match_numpy(n):
    rng = np.random.default_rng(n)
    a = np.stack([spd(rng, n, cond) for cond in (1.0, 1e2, 1e4) for _ in range(4)])
    b = rng.normal(size=(len(a), n, 3))
    low = jax.jit(jax.vmap(osc.cholesky))(jnp.asarray(a, jnp.float32))
    np.testing.assert_allclose(np.asarray(low), np.linalg.cholesky(a), atol=2e-5 * np.sqrt(np.abs(a).max()))
    x = np.asarray(jax.jit(jax.vmap(osc.cho_solve))(low, jnp.asarray(b, jnp.float32)))
    ref = np.linalg.solve(a, b)
    scale = np.abs(ref).max(axis=(1, 2), keepdims=True)
    cond = np.linalg.cond(a)[:, None, None]
    assert np.all(np.abs(x - ref) <= 1e-6 * cond * scale + 1e-6), np.abs(x - ref).max()
    not_pd = a[0] - 2.0 * np.eye(n)  # an eigenvalue below zero: NaN, as LAPACK's factorisation fails
    assert np.isnan(np.asarray(osc.cholesky(jnp.asarray(not_pd, jnp.float32)))).any()


def law_numpy(arm, kin, target, g):
    """The module docstring's law, float64, with an explicit inverse (written again, not calling the package)."""
    kin = {k: np.asarray(v, np.float64) for k, v in kin._asdict().items()}
    rot, rot_des = kin["rot"], np.asarray(arm.home_rot, np.float64)
    e_rot = 0.5 * np.sum(np.cross(rot.T, rot_des.T), axis=0)
    xdd = np.r_[target.acc + g.kp_pos * (target.pos - kin["pos"]) + g.kd_pos * (target.vel - kin["vel"]),
                g.kp_rot * e_rot - g.kd_rot * kin["omega"]] - kin["jdot_qdot"]
    jac, mass = kin["jac"], kin["mass"]
    minv_jt = np.linalg.solve(mass, jac.T)
    lam = np.linalg.inv(jac @ minv_jt + g.reg * np.eye(6))
    jbar = minv_jt @ lam
    posture = mass @ (g.kp_null * (np.asarray(arm.home_q) - kin["q"]) - g.kd_null * kin["qd"])
    return jac.T @ (lam @ xdd) + kin["bias"] + posture - jac.T @ (jbar.T @ posture)


def test_law_matches_numpy_float64_on_mujoco_kinematics(env):
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    rng = np.random.default_rng(0)
    n, g = env.num_arm_dofs, osc.OSCGains()
    arm = Arm(home_q=jnp.asarray(env.arm_home, jnp.float32), home_rot=jnp.asarray(env.cup_home_rot, jnp.float32),
              torque_limit=jnp.full((n,), 1e9, jnp.float32))  # unclipped: the whole law is compared
    kins, targets = [], []
    for _ in range(32):  # random arm postures within the joint ranges, random velocities and targets
        d.qpos[:n] = rng.uniform(m.jnt_range[:n, 0], m.jnt_range[:n, 1])
        d.qvel[:n] = rng.normal(scale=1.0, size=n)
        mujoco.mj_forward(m, d)
        jp, jr, jdp, jdr = (np.zeros((3, m.nv)) for _ in range(4))
        mujoco.mj_jacSite(m, d, jp, jr, env.cup_site)
        mujoco.mj_jacDot(m, d, jdp, jdr, d.site_xpos[env.cup_site], env.cup_body)
        mass = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, mass)
        jac, qd = np.vstack([jp, jr])[:, :n], d.qvel[:n].copy()
        twist = jac @ qd
        kins.append(ArmKinematics(pos=d.site_xpos[env.cup_site].copy(), rot=d.site_xmat[env.cup_site].reshape(3, 3),
                                  vel=twist[:3], omega=twist[3:], jac=jac, jdot_qdot=np.vstack([jdp, jdr])[:, :n] @ qd,
                                  mass=mass[:n, :n], bias=(d.qfrc_bias - d.qfrc_passive)[:n], q=d.qpos[:n].copy(),
                                  qd=qd))
        targets.append(osc.CupTarget(pos=kins[-1].pos + rng.normal(scale=0.05, size=3),
                                     vel=rng.normal(scale=0.5, size=3), acc=rng.normal(scale=5.0, size=3)))
    stack = lambda xs: jax.tree.map(lambda *a: jnp.asarray(np.stack(a), jnp.float32), *xs)  # noqa: E731
    tau = np.asarray(jax.jit(jax.vmap(lambda k, t: osc.osc_torque(arm, k, t, g)))(stack(kins), stack(targets)))
    ref = np.stack([law_numpy(arm, k, t, g) for k, t in zip(kins, targets, strict=True)])
    err = np.abs(tau - ref).max(axis=1) / np.abs(ref).max(axis=1)
    assert np.abs(ref).max() > 10.0  # the targets ask for real torques
    assert err.max() < 1e-4, err  # float32 rounding of a well-posed solve
