"""The model against C MuJoCo, initial conditions, and the task signals."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_ballcup import env as env_lib
from mjx_ballcup.physics import mjx as mjx_physics

# with the CLI tests on one worker (the suite is balanced over two; the reference test reuses their programs)
pytestmark = pytest.mark.xdist_group("pipeline")


mjx = mjx_physics.mjx

STEPS = 500


def _c_hold_run(env, qpos, qvel, moving: bool):
    """C MuJoCo, arm under a PD + gravity law (computed each step from C's own state); returns the torque
    sequence and the ball/cup positions per step."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    d.qvel[:] = qvel
    home = env.arm_home.astype(np.float64)
    ctrls, cup, ball = [], [], []
    for i in range(STEPS):
        mujoco.mj_step1(m, d)
        q_des = home + (np.array([0.3, 0.2, 0.3, -0.4, 0.3, 0.2, 0.2]) * np.sin(2 * np.pi * i / STEPS) if moving else 0)
        tau = d.qfrc_bias[:7] + 200.0 * (q_des - d.qpos[:7]) - 20.0 * d.qvel[:7]
        tau = np.clip(tau, -env.torque_limit, env.torque_limit)
        d.ctrl[:] = tau
        ctrls.append(tau.copy())
        mujoco.mj_step2(m, d)
        mujoco.mj_kinematics(m, d)
        cup.append(d.site_xpos[env.cup_site].copy())
        ball.append(d.site_xpos[env.ball_site].copy())
    return np.array(ctrls), np.array(cup), np.array(ball), d


def _scenario(env, name):
    qpos, qvel = env.nominal_qpos.copy(), env.nominal_qvel.copy()
    b = env.ball_qpos
    anchor = env.anchor_home.astype(np.float64)
    if name == "swinging":
        off = np.array([0.15, 0.06])
        qpos[b:b + 3] = anchor + np.r_[off, -np.sqrt(env.geometry.rest_length**2 - off @ off)]
        qvel[env.ball_dof:env.ball_dof + 3] = [0.3, -0.4, 0.0]
    elif name == "in_cup":
        qpos[b:b + 3] = env.cup_home_pos + np.array([0.012, -0.008, 0.05])
        qvel[env.ball_dof:env.ball_dof + 3] = [0.2, 0.1, -0.3]
    return qpos, qvel


@pytest.mark.slow  # in the long set (with tests/test_reference.py's MJX run): the README's command stays within 5 min
@pytest.mark.parametrize("name", ["hanging", "swinging", "in_cup", "arm_moving"])
def test_mjx_matches_c_mujoco(env, mjx_scan, name):
    qpos, qvel = _scenario(env, name)
    ctrls, cup_c, ball_c, d_end = _c_hold_run(env, qpos, qvel, moving=(name == "arm_moving"))
    d0 = mujoco.MjData(env.mj_model)
    d0.qpos[:] = qpos
    d0.qvel[:] = qvel
    qpos_x, _ = mjx_scan(mjx.put_data(env.mj_model, d0), jnp.asarray(ctrls, jnp.float32))
    # positions from MJX's qpos through C kinematics, step by step
    dk = mujoco.MjData(env.mj_model)
    cup_x, ball_x = [], []
    for q in np.asarray(qpos_x, np.float64):
        dk.qpos[:] = q
        mujoco.mj_kinematics(env.mj_model, dk)
        cup_x.append(dk.site_xpos[env.cup_site].copy())
        ball_x.append(dk.site_xpos[env.ball_site].copy())
    err_cup = np.abs(np.array(cup_x) - cup_c).max()
    err_ball = np.abs(np.array(ball_x) - ball_c).max()
    print(f"{name}: max |MJX - C| over {STEPS} steps: cup {err_cup:.2e} m, ball {err_ball:.2e} m")
    assert err_cup < 1e-4 and err_ball < 1e-4
    if name == "in_cup":  # the scenario really exercises the cup's contacts
        assert d_end.ncon >= 1
        local = env_lib.ball_in_cup_frame(cup_c[-1], env.cup_home_rot, ball_c[-1])
        assert 0 < local[2] < env.geometry.cup_depth and np.linalg.norm(local[:2]) < env.geometry.cup_inner_radius


def test_jacobians_and_mass_matrix_match_c(env):
    m = env.mj_model
    mx = env.mjx_model
    rng = np.random.default_rng(0)
    lo, hi = env.joint_range[:, 0], env.joint_range[:, 1]

    @jax.jit
    def quantities(d):
        return mjx_physics.jacobians(mx, d, env.cup_site, env.cup_body)

    for _ in range(3):
        d = mujoco.MjData(m)
        d.qpos[:] = env.nominal_qpos
        d.qpos[:7] = rng.uniform(0.7 * lo, 0.7 * hi)
        d.qvel[:7] = rng.normal(0, 1.0, 7)
        mujoco.mj_forward(m, d)
        jp_c, jr_c = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp_c, jr_c, env.cup_site)
        jdp_c, jdr_c = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacDot(m, d, jdp_c, jdr_c, d.site_xpos[env.cup_site], env.cup_body)
        mass_c = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, mass_c)
        (jp, jr), (jdp, jdr), mass = quantities(mjx.put_data(m, d))
        np.testing.assert_allclose(np.asarray(jp).T, jp_c, atol=1e-5)
        np.testing.assert_allclose(np.asarray(jr).T, jr_c, atol=1e-5)
        np.testing.assert_allclose(np.asarray(jdp).T, jdp_c, atol=1e-4)
        np.testing.assert_allclose(np.asarray(jdr).T, jdr_c, atol=1e-4)
        np.testing.assert_allclose(np.asarray(mass), mass_c, atol=1e-5)
        # the free ball does not couple into the arm's inertia
        assert np.all(mass_c[:7, 7:] == 0)


def test_model_structure(env):
    m = env.mj_model
    assert m.njnt == 8 and m.nu == 7
    assert np.all(m.jnt_limited[:7]) and np.all(m.actuator_ctrllimited)
    assert np.all(m.dof_damping[:7] > 0) and np.all(m.dof_armature[:7] > 0)
    # only ball-cup pairs collide
    mx = env.mjx_model
    d = jax.jit(lambda d: mjx.fwd_position(mx, d))(env.mjx_data0)
    g1, g2 = np.asarray(d._impl.contact.geom1), np.asarray(d._impl.contact.geom2)  # noqa: SLF001
    ball_geom = [g for g in range(m.ngeom) if m.geom_bodyid[g] == env.ball_body][0]
    assert len(g1) > 0 and np.all((g1 == ball_geom) | (g2 == ball_geom))
    cup_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == env.cup_body}
    assert set(g1.tolist() + g2.tolist()) == cup_geoms | {ball_geom}
    # the start state: ball at rest straight below the anchor, string at its rest length (<= L + sag)
    g = env.geometry
    rel = env.nominal_qpos[env.ball_qpos:env.ball_qpos + 3] - env.anchor_home
    assert abs(rel[0]) < 1e-6 and abs(rel[1]) < 1e-6 and rel[2] < 0  # anchor_home is float32
    assert np.all(env.nominal_qvel == 0)
    assert g.string_length <= g.rest_length < g.string_length + 2e-3


def test_initial_conditions_statistics_and_string(env):
    params = env_lib.TaskParams(pos_std=0.02, vel_std=0.2)
    keys = jax.random.split(jax.random.key(1), 4000)
    data = jax.vmap(lambda k: env_lib.reset(k, env, params))(keys)
    pos = np.asarray(data.qpos[:, env.ball_qpos:env.ball_qpos + 3])
    vel = np.asarray(data.qvel[:, env.ball_dof:env.ball_dof + 3])
    rel = pos - env.anchor_home
    n = len(keys)
    for k, std in [(0, 0.02), (1, 0.02)]:
        assert abs(rel[:, k].mean()) < 4 * std / np.sqrt(n)
        assert abs(rel[:, k].std() / std - 1) < 0.05
    for k in (0, 1):
        assert abs(vel[:, k].mean()) < 4 * 0.2 / np.sqrt(n)
        assert abs(vel[:, k].std() / 0.2 - 1) < 0.05
    length = np.linalg.norm(rel, axis=1)
    np.testing.assert_allclose(length, env.geometry.rest_length, atol=2e-6)
    np.testing.assert_allclose(np.sum(rel * vel, axis=1), 0.0, atol=1e-5)  # no stretching velocity
    assert np.all(rel[:, 2] < -0.3)  # below the anchor, far from the cup walls
    # the arm starts at home, at rest
    np.testing.assert_array_equal(np.asarray(data.qpos[:, :7]), np.broadcast_to(env.arm_home, (n, 7)))
    assert np.all(np.asarray(data.qvel[:, :7]) == 0)


def _scripted(env, heights, offset=(0.0, 0.0), rot=None):
    """A trajectory with the cup at home and the ball at given heights above the cup bottom."""
    t = len(heights)
    cup = np.tile(env.cup_home_pos, (t, 1))
    rot = np.tile(env.cup_home_rot if rot is None else rot, (t, 1, 1))
    ball = cup + np.c_[np.full(t, offset[0]), np.full(t, offset[1]), heights]
    vel = np.gradient(ball, axis=0)
    return [jnp.asarray(x, jnp.float32) for x in (cup, rot, ball, vel)]


def test_reward_fires_once_on_a_downward_pass(env):
    depth = env.geometry.cup_depth
    heights = np.r_[np.linspace(-0.2, depth + 0.1, 30), np.linspace(depth + 0.1, 0.03, 20)]  # up, then down
    sig = env_lib.task_signals(env, *_scripted(env, heights, offset=(0.01, 0.0)))
    r = np.asarray(sig.rewards)
    assert np.count_nonzero(r) == 1
    np.testing.assert_allclose(r.max(), np.exp(-10000 * 0.01**2), rtol=1e-5)
    np.testing.assert_allclose(float(sig.ret), r.max() / len(heights), rtol=1e-6)
    np.testing.assert_allclose(float(sig.log_ret), np.log(r.max() / len(heights)), rtol=1e-5)
    # a 20 cm miss: the reward underflows float32, the log-return does not
    far = env_lib.task_signals(env, *_scripted(env, heights, offset=(0.2, 0.0)))
    assert float(far.ret) == 0.0
    np.testing.assert_allclose(float(far.log_ret), -10000 * 0.2**2 - np.log(len(heights)), rtol=1e-5)
    assert bool(sig.success) and not bool(sig.diverged)
    # the upward pass alone gives nothing, and a ball that stays below gives nothing
    up = env_lib.task_signals(env, *_scripted(env, np.linspace(-0.2, depth + 0.1, 30)))
    below = env_lib.task_signals(env, *_scripted(env, np.full(40, -0.3)))
    assert float(up.ret) == 0.0 and float(below.ret) == 0.0
    assert float(up.log_ret) == -np.inf and float(below.log_ret) == -np.inf
    assert not bool(up.success) and not bool(below.success)


def test_success_on_scripted_states(env):
    g = env.geometry
    inside = env_lib.task_signals(env, *_scripted(env, np.full(5, 0.03), offset=(0.01, 0.01)))
    beside = env_lib.task_signals(env, *_scripted(env, np.full(5, 0.03), offset=(g.cup_inner_radius + 0.03, 0)))
    above = env_lib.task_signals(env, *_scripted(env, np.full(5, g.cup_depth + 0.05)))
    assert bool(inside.success) and not bool(beside.success) and not bool(above.success)
    # in the cup's frame: a cup tilted by 90 degrees does not count a ball at the same world offset
    tilted = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)
    side = env_lib.task_signals(env, *_scripted(env, np.full(5, 0.03), offset=(0.01, 0.01), rot=tilted))
    assert not bool(side.success)


def test_diverged_rollouts_are_flagged(env):
    cup, rot, ball, vel = _scripted(env, np.r_[np.linspace(-0.2, 0.2, 10), np.linspace(0.2, 0.03, 10)])
    ok = env_lib.task_signals(env, cup, rot, ball, vel)
    assert float(ok.ret) > 0 and not bool(ok.diverged)
    bad = env_lib.task_signals(env, cup, rot, ball.at[5, 0].set(jnp.nan), vel)
    assert bool(bad.diverged) and float(bad.ret) == 0.0 and not bool(bad.success)
    assert float(bad.log_ret) == -np.inf
    g = env.geometry
    wall = env_lib.task_signals(env, *_scripted(env, np.full(5, 0.04), offset=(g.cup_inner_radius + 0.003, 0)))
    assert bool(wall.diverged)


def test_absurd_rollouts_are_flagged_and_count_as_diverged(env):
    """Targets beyond MAX_TARGET_DISTANCE from the shoulder, or a torque at its limit in more than
    MAX_SATURATED_SHARE of the steps, on a scripted catch that succeeds otherwise."""
    cup, rot, ball, vel = _scripted(env, np.r_[np.linspace(-0.2, 0.2, 10), np.linspace(0.2, 0.03, 10)])
    t = cup.shape[0]
    near = jnp.asarray(env.shoulder) + jnp.array([0.5, 0.0, 0.0])
    targets = jnp.tile(near, (t, 1))
    lim = jnp.asarray(env.torque_limit)
    calm = jnp.zeros((t, 7))
    ok = env_lib.task_signals(env, cup, rot, ball, vel, target_pos=targets, torque=calm)
    assert bool(ok.success) and not bool(ok.absurd) and not bool(ok.diverged)
    far = targets.at[3].set(jnp.asarray(env.shoulder) + jnp.array([0.0, env_lib.MAX_TARGET_DISTANCE + 0.01, 0.0]))
    bad = env_lib.task_signals(env, cup, rot, ball, vel, target_pos=far, torque=calm)
    assert bool(bad.absurd) and bool(bad.diverged) and not bool(bad.success) and float(bad.ret) == 0.0
    assert float(bad.log_ret) == -np.inf  # weight 0 in learning
    n_sat = int(np.ceil(env_lib.MAX_SATURATED_SHARE * t))  # strictly more than the share: flagged
    for n, flagged in ((n_sat if n_sat / t > env_lib.MAX_SATURATED_SHARE else n_sat + 1, True), (n_sat - 1, False)):
        tau = calm.at[:n, 2].set(-lim[2])
        sig = env_lib.task_signals(env, cup, rot, ball, vel, target_pos=targets, torque=tau)
        assert bool(sig.absurd) == flagged and bool(sig.success) != flagged, (n, t)
    nan_target = env_lib.task_signals(env, cup, rot, ball, vel, target_pos=targets.at[0, 0].set(jnp.nan), torque=calm)
    assert bool(nan_target.absurd)
