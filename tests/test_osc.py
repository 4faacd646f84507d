"""The operational-space law against the same equations in NumPy float64 (mjx_ballcup.reference.osc_numpy:
np.linalg.solve / inv), on C MuJoCo's own Jacobians, mass matrix and bias at random arm states, and its small
Cholesky helpers against NumPy's."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_ballcup import osc, reference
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


def test_law_matches_numpy_float64_on_mujoco_kinematics(env):
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    rng = np.random.default_rng(0)
    n, g = env.num_arm_dofs, osc.OSCGains()
    arm = Arm(home_q=jnp.asarray(env.arm_home, jnp.float32), home_rot=jnp.asarray(env.cup_home_rot, jnp.float32),
              torque_limit=jnp.full((n,), 1e9, jnp.float32))  # unclipped: the whole law is compared
    kins, targets, ref = [], [], []
    for _ in range(32):  # random arm postures within the joint ranges, random velocities and targets
        d.qpos[:n] = rng.uniform(m.jnt_range[:n, 0], m.jnt_range[:n, 1])
        d.qvel[:n] = rng.normal(scale=1.0, size=n)
        mujoco.mj_forward(m, d)
        kins.append(ArmKinematics(**reference.arm_kinematics_c(env, m, d, n)))
        targets.append(osc.CupTarget(pos=kins[-1].pos + rng.normal(scale=0.05, size=3),
                                     vel=rng.normal(scale=0.5, size=3), acc=rng.normal(scale=5.0, size=3)))
        ref.append(reference.osc_numpy(env, m, d, *targets[-1], g, clip=False))  # float64, explicit inverse
    stack = lambda xs: jax.tree.map(lambda *a: jnp.asarray(np.stack(a), jnp.float32), *xs)  # noqa: E731
    tau = np.asarray(jax.jit(jax.vmap(lambda k, t: osc.osc_torque(arm, k, t, g)))(stack(kins), stack(targets)))
    ref = np.stack(ref)
    err = np.abs(tau - ref).max(axis=1) / np.abs(ref).max(axis=1)
    assert np.abs(ref).max() > 10.0  # the targets ask for real torques
    assert err.max() < 1e-4, err  # float32 rounding of a well-posed solve
