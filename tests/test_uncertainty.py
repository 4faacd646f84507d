"""The uncertain model (mjx_ballcup/uncertainty.py): its draws, each backend stepping them (C MuJoCo's per-instance
models against MuJoCo models edited by hand, MJX's fields against MuJoCo's own copy to MJX), the controller's
nominal law, the torque noise, the two backends against each other under randomization, and the front doors."""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import mjx_ballcup as mb
from mjx_ballcup import build, config, physics, policyfile, stepenv, uncertainty
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib
from mjx_ballcup.physics import c as c_physics
from mjx_ballcup.physics import mjx as mjx_physics

WIDE = uncertainty.ModelParams(string_length=0.02, ball_mass=0.3, damping=0.3, torque=0.0, friction=0.05,
                               cup_radius=0.002)
TRUNC_STD = 0.9866  # the std of a standard normal truncated at +-3
TRUNC_ABS_MEAN = 0.7912  # the mean of its magnitude: sqrt(2 / pi) (1 - exp(-4.5)) / erf(3 / sqrt(2))


def draws(env, params, n, seed=0):
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.vmap(lambda k: uncertainty.draw(k, params, uncertainty.nominal(env)))(keys)


def test_the_draws_have_the_stated_stds_and_zero_is_the_nominal_model(env):
    nom = uncertainty.nominal(env)
    p = uncertainty.ModelParams(string_length=0.005, ball_mass=0.05, damping=0.2, torque=0.01, friction=0.02,
                                cup_radius=0.001)
    d = draws(env, p, 20_000)
    for value, base, std in [(d.string_length, nom.string_length, 0.005), (d.cup_radius, nom.cup_radius, 0.001),
                             (d.ball_mass / nom.ball_mass, 1.0, 0.05),
                             (np.asarray(d.damping) / nom.damping, 1.0, 0.2)]:
        value = np.asarray(value)
        assert abs(value.mean() - base) < 4 * std / np.sqrt(value.size)
        assert abs(value.std() / (std * TRUNC_STD) - 1) < 0.03
        assert np.abs(value - base).max() <= 3 * std * (1 + 1e-5)  # truncated at 3 std
    # each joint its own damping; torque noise at the stated share of each joint's limit, fresh per step
    z = np.asarray(d.damping) / nom.damping
    assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 0.03
    tau = np.asarray(jax.vmap(lambda m: jax.vmap(lambda k: uncertainty.torque_noise(m, k))(jnp.arange(3)))(
        jax.tree.map(lambda a: a[:2000], d)))
    np.testing.assert_allclose(tau.std(axis=(0, 1)) / (0.01 * nom.torque_limit), 1.0, atol=0.05)
    assert not np.allclose(tau[:, 0], tau[:, 1])
    # each joint's friction the magnitude of a truncated normal, a share of its torque limit
    f = np.asarray(d.friction) / (0.02 * nom.torque_limit)
    assert f.min() >= 0 and f.max() <= 3 * (1 + 1e-5) and abs(np.corrcoef(f[:, 0], f[:, 1])[0, 1]) < 0.03
    np.testing.assert_allclose(f.mean(axis=0), TRUNC_ABS_MEAN, atol=4 * 0.6 / np.sqrt(f.shape[0]))
    zero = draws(env, uncertainty.ModelParams(), 3)
    assert zero.friction is None and zero.torque_std is None and zero.cup_radius is None and zero.cup_inertia is None
    assert abs(np.corrcoef(np.asarray(d.cup_radius), np.asarray(d.string_length))[0, 1]) < 0.03  # its own key
    np.testing.assert_array_equal(zero.string_length, np.float32(nom.string_length))
    np.testing.assert_array_equal(zero.ball_mass, np.float32(nom.ball_mass))
    np.testing.assert_array_equal(zero.damping, np.broadcast_to(nom.damping, (3, 7)))


def test_the_start_is_the_nominal_starts_ball_at_the_drawn_strings_rest_length(env):
    key = jax.random.key(5)
    task = env_lib.noise(2.0, model=uncertainty.ModelParams(string_length=0.01))
    plain, start = build.start(env, key, task), build.start(env, key, task, uncertain=True)
    ball = slice(env.ball_qpos, env.ball_qpos + 3)
    anchor = np.asarray(env.anchor_home)
    r0 = np.linalg.norm(np.asarray(plain.qpos[ball]) - anchor)
    r1 = np.linalg.norm(np.asarray(start.data.qpos[ball]) - anchor)
    np.testing.assert_allclose(r0, env.geometry.rest_length, atol=1e-6)
    np.testing.assert_allclose(r1 - r0, float(start.model.string_length) - env.geometry.string_length, atol=1e-6)
    assert abs(r1 - r0) > 1e-3
    np.testing.assert_allclose(start.data.qpos[:7], plain.qpos[:7])  # the arm's start is the nominal one
    # the camera's key is that of the perceived task without an uncertain model
    both = build.start(env, key, task, perceived=True, uncertain=True)
    np.testing.assert_array_equal(both.camera.key, build.start(env, key, task, perceived=True).camera.key)


def edited(env, draw, i, set_const=False):
    """A copy of the MuJoCo model with draw ``i``'s numbers written by hand, and the constants that follow from the
    ball's mass: those of the draw, or (``set_const``) MuJoCo's own (mj_setConst)."""
    m = copy.deepcopy(env.mj_model)
    L, mass, inv, damping = (np.asarray(x, np.float64)[i] for x in (draw.string_length, draw.ball_mass,
                                                                     draw.string_invweight, draw.damping))
    b, base = env.ball_body, env.mj_model
    scale = mass / base.body_mass[b]
    m.tendon_range[env.string_tendon, 1] = L
    m.body_inertia[b] = base.body_inertia[b] * scale
    m.body_mass[b] = mass
    m.dof_damping[:7] = damping
    if draw.friction is not None:
        m.dof_frictionloss[:7] = np.asarray(draw.friction, np.float64)[i]
    if draw.cup_scale is not None:
        walls = list(uncertainty.nominal(env).cup_walls)
        m.geom_pos[walls, :2] = base.geom_pos[walls, :2] * np.float64(np.asarray(draw.cup_scale)[i])
        m.body_inertia[env.cup_body] = np.asarray(draw.cup_inertia, np.float64)[i]
    if set_const:
        mujoco.mj_setConst(m, mujoco.MjData(m))
        return m
    dofs = slice(env.ball_dof, env.ball_dof + 6)
    m.body_subtreemass[[b, 0]] = base.body_subtreemass[[b, 0]] + (mass - base.body_mass[b])
    m.body_invweight0[b] = base.body_invweight0[b] / scale
    m.dof_invweight0[dofs] = base.dof_invweight0[dofs] / scale
    m.dof_M0[dofs] = base.dof_M0[dofs] * scale
    m.tendon_invweight0[env.string_tendon] = inv
    return m


def test_each_c_instance_steps_its_drawn_model_as_mujoco_does_that_model(env):
    """Three instances with three draws (friction and the cup's radius too) in one native call step exactly (bit for
    bit) what C MuJoCo steps with each model edited by hand, and so do draws without friction or a drawn radius after
    them on the same instances; MJX's per-rollout fields are MuJoCo's own copy of those models to MJX."""
    d = draws(env, WIDE, 3, seed=1)
    phys = physics.make("c", env, 0.01)
    d0 = build.start(env, jax.random.key(2), env_lib.noise(1.0))
    taus = jnp.asarray(np.random.default_rng(0).normal(0, 3.0, (30, 7)), jnp.float32)

    def run(ph):
        def body(c, tau):
            c = ph.advance(c, c, tau)
            return c, c.bits
        return jax.lax.scan(body, ph.init(d0), taus)[1]

    def by_hand(m):  # C MuJoCo stepping the model m
        return np.asarray(jax.jit(lambda: run(c_physics.make(
            m, env.mjx_model, env.timestep, 0.01, site=env.cup_site, body=env.cup_body, num_arm_dofs=7)))())

    drawn = np.asarray(jax.jit(jax.vmap(lambda draw: run(phys.with_model(draw))))(d))
    nominal = np.asarray(jax.jit(lambda: run(phys))())
    # the same instances' copies of the model: their friction, walls and cup inertia put back
    smooth = d._replace(friction=None, cup_radius=None, cup_scale=None, cup_inertia=None)
    after = np.asarray(jax.jit(jax.vmap(lambda draw: run(phys.with_model(draw))))(smooth))
    for i in range(3):
        np.testing.assert_array_equal(after[i], by_hand(edited(env, smooth, i)))
        assert not np.array_equal(after[i], drawn[i])
        m = edited(env, d, i)
        np.testing.assert_array_equal(drawn[i], by_hand(m))
        assert not np.array_equal(drawn[i], nominal)
        # MuJoCo's own constants for that model (mj_setConst): the ball's within float32 rounding; the arm's, which
        # the cup's drawn inertia moves and the draw does not write, within 0.5 % (the string's within 1e-4)
        full = edited(env, d, i, set_const=True)
        b, dofs = env.ball_body, slice(env.ball_dof, env.ball_dof + 6)
        every = slice(None)
        for f, at, rtol in [("body_subtreemass", every, 1e-6), ("body_invweight0", b, 1e-6),
                            ("dof_invweight0", dofs, 1e-6), ("dof_M0", dofs, 1e-6), ("tendon_invweight0", every, 1e-4)]:
            np.testing.assert_allclose(getattr(m, f)[at], getattr(full, f)[at], rtol=rtol, err_msg=f)
            np.testing.assert_allclose(getattr(m, f), getattr(full, f), rtol=5e-3, err_msg=f)
        mx = uncertainty.mjx_model(env.mjx_model, jax.tree.map(lambda a, i=i: a[i], d), tendon=env.string_tendon,
                                   ball_body=env.ball_body, cup=(env.cup_body, uncertainty.nominal(env).cup_walls))
        ref = mjx_physics.put_model(m)
        for f in ("tendon_range", "tendon_invweight0", "body_mass", "body_inertia", "body_subtreemass", "geom_pos",
                  "body_invweight0", "dof_invweight0", "dof_M0", "dof_damping", "dof_frictionloss"):
            np.testing.assert_allclose(getattr(mx, f), getattr(ref, f), rtol=1e-6, err_msg=f)
        np.testing.assert_array_equal(mx._impl.dof_hasfrictionloss, ref._impl.dof_hasfrictionloss)
        assert mx._impl.dof_hasfrictionloss[:7].all() and not env.mjx_model._impl.dof_hasfrictionloss.any()


def test_a_drawn_cup_radius_moves_the_walls_closed_its_inertia_is_mujocos_and_the_success_test_reads_it(env):
    """The cup's walls at the smallest and largest draws (3 stds of the largest std): the walls' centre line is the
    drawn radius plus half their thickness, and each end of a wall's inner face lies inside its neighbour (no gap); the
    cup's inertia is MuJoCo's own compile of the model with the walls moved; a ball resting at a radius between the
    nominal and a larger drawn radius is in the cup for the drawn model and in the wall for the nominal one; a
    rollout of a drawn model carries its radius."""
    nom, m = uncertainty.nominal(env), env.mj_model
    walls, t = list(nom.cup_walls), env.geometry.cup_wall_thickness
    for z in (-3.0, 3.0):
        radius = nom.cup_radius + z * uncertainty.LIMITS["cup_radius_std"]
        scale = (radius + t / 2) / nom.cup_wall_centre
        pos = m.geom_pos[walls].copy()
        pos[:, :2] *= scale
        centre = np.linalg.norm(pos[:, :2], axis=1)  # (the file's positions have five decimals)
        np.testing.assert_allclose(centre.mean(), radius + t / 2, rtol=1e-9)
        np.testing.assert_allclose(centre, radius + t / 2, atol=2e-6)
        rots = []
        for g in walls:
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, m.geom_quat[g])
            rots.append(rot.reshape(3, 3))
        hx, hy = m.geom_size[walls[0]][:2]  # each wall a box: x its thickness (radial), y its width
        for i, (p, rot) in enumerate(zip(pos, rots, strict=True)):
            for side in (-1, 1):  # each end of its inner face lies inside a neighbouring wall: the ring is closed
                corner = p + rot @ np.array([-hx, side * hy, 0.0])
                inside = [np.all(np.abs((rot_j.T @ (corner - p_j))[:2]) <= [hx, hy])
                          for j, (p_j, rot_j) in enumerate(zip(pos, rots, strict=True)) if j != i]
                assert any(inside), f"wall {i} leaves a gap at radius {radius}"
        spec = mujoco.MjSpec.from_file(env.xml_path)
        for g in walls:
            spec.geom(m.geom(g).name).pos[:2] = spec.geom(m.geom(g).name).pos[:2] * scale
        compiled = spec.compile()
        drawn = nom.cup_inertia + (scale**2 - 1) * nom.cup_inertia_change  # in the nominal principal axes

        def tensor(model, principal):  # the cup's inertia tensor in its body frame
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, model.body_iquat[env.cup_body])
            return rot.reshape(3, 3) @ np.diag(principal) @ rot.reshape(3, 3).T

        np.testing.assert_allclose(tensor(m, drawn), tensor(compiled, compiled.body_inertia[env.cup_body]), rtol=1e-5,
                                   atol=1e-6 * drawn.max())
        assert abs(drawn[0] / nom.cup_inertia[0] - 1) > 0.05
    # the success test: the ball at rest on the bottom, 1 mm inside a cup 4 mm wider than the nominal one
    T, r = 5, env.geometry.cup_inner_radius + 0.003
    local = jnp.tile(jnp.array([r, 0.0, env.geometry.ball_radius]), (T, 1))
    args = (jnp.zeros((T, 3)), jnp.tile(jnp.eye(3), (T, 1, 1)), local, jnp.zeros((T, 3)))
    wide = env_lib.task_signals(env, *args, cup_radius=jnp.full(T, r + 0.001))
    plain = env_lib.task_signals(env, *args)
    assert bool(wide.success) and not bool(wide.diverged)
    assert not bool(plain.success) and bool(plain.diverged)  # in the nominal cup's wall
    # a rollout of a drawn model carries its radius; one without it does not
    task = env_lib.noise(1.0, model=uncertainty.ModelParams(cup_radius=0.002))
    start = build.start(env, jax.random.key(0), task, uncertain=True)
    ro = build.policy_rollout(env, *policyfile.load_policy(policyfile.shipped("robust_learned"))[:1],
                              rollout_lib.RolloutConfig(horizon=3), "c", uncertain=True)
    params = policyfile.load_policy(policyfile.shipped("robust_learned"))[1]
    traj, _ = jax.jit(ro)(params, start)
    np.testing.assert_array_equal(traj.cup_radius, np.full(3, np.float32(start.model.cup_radius)))
    assert abs(float(start.model.cup_radius) - nom.cup_radius) > 1e-5
    plain_start = build.start(env, jax.random.key(0), env_lib.noise(1.0, model=uncertainty.ModelParams(
        string_length=0.001)), uncertain=True)
    assert plain_start.model.cup_radius is None and jax.jit(ro)(params, plain_start)[0].cup_radius is None


def test_the_controller_keeps_the_nominal_model_and_the_torque_noise_is_added(env):
    phys = physics.make("c", env, 0.01)
    d = draws(env, WIDE._replace(torque=0.05), 1, seed=3)
    one = jax.tree.map(lambda a: a[0], d)
    rng = np.random.default_rng(1)
    d0 = env.mjx_data0.replace(qvel=env.mjx_data0.qvel.at[:7].set(jnp.asarray(rng.normal(0, 1.0, 7), jnp.float32)))
    tau = jnp.asarray(rng.normal(0, 3.0, 7), jnp.float32)

    @jax.jit
    def go():
        ph = phys.with_model(one)
        c_drawn, c_nom = ph.init(d0), phys.init(d0)
        kin_d, kin_n = ph.kinematics(c_drawn), phys.kinematics(c_nom)
        quiet = phys.with_model(one._replace(torque_std=jnp.zeros(7)))
        noisy = ph.advance(c_drawn, c_drawn, tau).bits
        by_hand = quiet.advance(c_drawn, c_drawn, tau + uncertainty.torque_noise(one, 0)).bits
        raw = c_physics.make(env.mj_model, env.mjx_model, env.timestep, 0.01, site=env.cup_site, body=env.cup_body,
                             num_arm_dofs=7, model_fields=(env.string_tendon, env.ball_body)).with_model(one)
        kin_raw = raw.kinematics(raw.init(d0))  # the drawn model's own, the damping's passive term put back
        kin_raw = kin_raw._replace(bias=kin_raw.bias + (jnp.asarray(env.mj_model.dof_damping[:7]) - one.damping)
                                   * kin_raw.qd)
        return kin_d, kin_n, kin_raw, noisy, by_hand, quiet.advance(c_drawn, c_drawn, tau).bits

    kin_d, kin_n, kin_raw, noisy, by_hand, quiet = go()
    # the law's bias and inertia: the simulator's with the drawn damping's passive force replaced by the nominal
    # damping's and the drawn cup's rotational inertia by the nominal cup's; that inertia moves them by far more
    np.testing.assert_allclose(kin_d.bias, kin_n.bias, rtol=1e-5, atol=1e-4)
    bar = 1e-7 * np.abs(kin_n.mass).max()  # float32 rounding
    np.testing.assert_allclose(kin_d.mass, kin_n.mass, rtol=1e-6, atol=bar)
    print("cup inertia's share of M, of the bias:", np.abs(kin_raw.mass - kin_n.mass).max(),
          np.abs(kin_raw.bias - kin_n.bias).max(), "left after the law:", np.abs(kin_d.mass - kin_n.mass).max(),
          np.abs(kin_d.bias - kin_n.bias).max())
    assert np.abs(kin_raw.mass - kin_n.mass).max() > 100 * bar
    assert np.abs(kin_d.bias - kin_n.bias).max() < 0.05 * np.abs(kin_raw.bias - kin_n.bias).max()  # its Euler terms
    np.testing.assert_array_equal(noisy, by_hand)
    assert not np.array_equal(noisy, quiet)


def test_an_unset_torque_noise_draws_none_and_steps_as_a_zero_one(env):
    """torque None (the config's unset torque_noise) compiles no draw per control step; the step is that of a
    torque noise of 0, bit for bit."""
    phys = physics.make("c", env, 0.01)
    d0, tau = env.mjx_data0, jnp.full(7, 0.5, jnp.float32)
    steps = {}
    for torque in (None, 0.0):
        one = jax.tree.map(lambda a: a[0], draws(env, WIDE._replace(torque=torque), 1, seed=3))
        assert (one.torque_std is None) == (torque is None)

        def go(one=one):
            ph = phys.with_model(one)
            c = ph.init(d0)
            return ph.advance(c, c, tau).bits

        steps[torque] = (np.asarray(jax.jit(go)()), str(jax.make_jaxpr(go)()).count("random_bits"))
    np.testing.assert_array_equal(steps[None][0], steps[0.0][0])
    assert steps[None][1] == 0 < steps[0.0][1]
    cfg = dataclasses.replace(config.default_config(), task=config.TaskConfig(damping_std=0.1))
    assert cfg.model_params() == uncertainty.ModelParams(0.0, 0.0, 0.1, None)
    with_noise = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, torque_noise=0.0))
    assert with_noise.model_params().torque == 0.0


def test_bad_settings_and_the_python_engine_are_named(env):
    with pytest.raises(config.ConfigError, match="task.damping_std must be in 0 .. 0.3"):
        config.TaskConfig(damping_std=-0.1)
    with pytest.raises(config.ConfigError, match="task.string_length_std"):
        config.TaskConfig(string_length_std=0.5)
    with pytest.raises(config.ConfigError, match="task.friction_std must be in 0 .. 0.05"):
        config.TaskConfig(friction_std=0.1)
    with pytest.raises(config.ConfigError, match="task.cup_radius_std must be in 0 .. 0.002"):
        config.TaskConfig(cup_radius_std=0.005)
    assert not config.TaskConfig().uncertain and config.TaskConfig(torque_noise=0.0).uncertain
    assert config.Config(task=config.TaskConfig(ball_mass_std=0.05)).model_params().ball_mass == 0.05
    assert config.default_config().model_params() is None
    phys = physics.make("c", env, 0.01, c_engine="python")
    with pytest.raises(ValueError, match="needs its native engine"):
        phys.with_model(jax.tree.map(lambda a: a[0], draws(env, WIDE, 1)))


def test_level_zero_is_one_start_only_where_nothing_is_drawn():
    """At no start noise the nominal rollout is one rollout, but a camera's or a model's draws still differ per start:
    every start is evaluated there."""
    from mjx_ballcup import evaluation

    cfg = config.realistic_config()
    cam, model = cfg.perception_params(), cfg.model_params()
    assert evaluation.starts_at(0.0, 200) == 1 and evaluation.starts_at(1.0, 200) == 200
    assert evaluation.starts_at(0.0, 200, cam, None) == 200 == evaluation.starts_at(0.0, 200, None, model)


@pytest.mark.slow
def test_evaluate_and_the_step_env_run_the_drawn_models_and_agree():
    """mb.evaluate on an uncertain task; the step-wise environment replaying the episodic rollouts' targets under
    the same draws ends each episode as the episodic rollout does."""
    task = dataclasses.replace(mb.default_config().task, backend="c", string_length_std=0.01, ball_mass_std=0.1,
                               damping_std=0.3, torque_noise=0.02, cup_radius_std=0.002)
    rows = mb.evaluate("robust_learned", noise_scales=(4.0,), num=16, task=task, log=None)
    nominal = mb.evaluate("robust_learned", noise_scales=(4.0,), num=16, log=None)
    assert rows[0]["n"] == 16 and rows[0]["mean_return"] != nominal[0]["mean_return"]
    cfg = dataclasses.replace(mb.default_config(), task=task)
    env = stepenv.make_env(cfg, action="target", noise_scale=4.0)
    coupled, params = policyfile.load_policy(policyfile.shipped("robust_learned"))[:2]
    keys = jax.random.split(jax.random.key(11), 4)
    tp = env_lib.noise(4.0, model=cfg.model_params())
    rec_task = env_lib.make_task(env.task)
    rec = rec_task._replace(record=lambda obs, kin, target, tau, d: (rec_task.record(obs, kin, target, tau, d),
                                                                      target))
    from mjx_ballcup import coupling

    ro = rollout_lib.make_rollout(physics.make("c", env.task, 0.01), rec,
                                  coupling.make_policy(coupled, env_lib.external_variable), cfg.rollout)

    @jax.jit
    def episodic(keys):
        def one(key):
            s = build.start(env.task, key, tp, uncertain=True)
            (traj, target), _ = ro(params, s.data, model=s.model)
            traj = env_lib.with_cup_radius(traj, s.model)
            return traj, target, env_lib.signals(env.task, traj)
        return jax.vmap(one)(keys)

    traj, target, sig = episodic(keys)
    acts = jnp.concatenate([target.pos - jnp.asarray(env.task.cup_home_pos), target.vel, target.acc], axis=-1)

    @jax.jit
    def stepped(keys, acts):
        def one(key, a):
            s = env.reset(key)
            s, pos = jax.lax.scan(lambda s, x: (env.step(s, x), s.pipeline_state.kin.pos), s, a)
            return pos, s
        return jax.vmap(one)(keys, acts)

    pos, last = stepped(keys, acts)
    np.testing.assert_allclose(pos, traj.cup_pos, atol=1e-5)
    np.testing.assert_array_equal(last.metrics["success"] > 0, np.asarray(sig.success))
    np.testing.assert_allclose(last.metrics["return"], sig.ret, rtol=1e-3, atol=1e-7)


@pytest.mark.slow
def test_mjx_and_c_agree_under_randomization_as_without_it(env):
    """The closed loop on drawn models: MJX against C MuJoCo within the bars the nominal model is held to
    (tests/test_reference.py: cup 1 mm, ball 3 mm over 2 s), the same successes; the draws move the paths by more."""
    coupled, params, _ = policyfile.load_policy(policyfile.shipped("reproduce_b_best"))
    rcfg = rollout_lib.RolloutConfig()
    task = env_lib.noise(1.0, model=uncertainty.ModelParams(string_length=0.005, ball_mass=0.05, damping=0.2,
                                                            torque=0.01, cup_radius=0.002))
    keys = jax.random.split(jax.random.key(1_000_003), 4)
    out = {}
    for be in ("c", "mjx"):
        ro = build.policy_rollout(env, coupled, rcfg, be, uncertain=True)
        out[be] = jax.jit(jax.vmap(lambda k, ro=ro: (lambda t: (t, env_lib.signals(env, t)))(
            ro(params, build.start(env, k, task, uncertain=True))[0])))(keys)
    plain = build.policy_rollout(env, coupled, rcfg, "c")
    nom = jax.jit(jax.vmap(lambda k: plain(params, build.start(env, k, task))[0]))(keys)
    (tc, sc), (tm, sm) = out["c"], out["mjx"]
    cup = np.abs(np.asarray(tc.cup_pos) - np.asarray(tm.cup_pos)).max()
    ball = np.abs(np.asarray(tc.ball_pos) - np.asarray(tm.ball_pos)).max()
    moved = np.abs(np.asarray(tc.ball_pos) - np.asarray(nom.ball_pos)).max(axis=(1, 2))
    print(f"drawn models, C vs MJX over 2 s: cup {1e3 * cup:.3f} mm, ball {1e3 * ball:.3f} mm; the draws move the "
          f"ball by {np.round(1e3 * moved, 1)} mm; success C {np.asarray(sc.success)}, MJX {np.asarray(sm.success)}")
    assert cup < 1e-3 and ball < 3e-3
    np.testing.assert_array_equal(np.asarray(sc.success), np.asarray(sm.success))
    assert np.any(np.asarray(sc.success))  # the contacts act: a ball lands in the cup
    assert np.all(moved > 3e-3)


@pytest.mark.slow
def test_mjx_and_c_step_the_same_dry_friction(env):
    """A drawn friction: one control step of MJX and of C MuJoCo from the same states, sliding and sticking (held
    against gravity, net torques below the friction), agree to float32 rounding; over 2 s of the closed loop the same
    successes. The paths agree less than without friction (measured at std 1 %: cup 1.7 mm, ball 7.1 mm against
    0.07 / 0.25 mm): which side of a stick-slip switch a joint takes turns on float32 rounding in MJX (about 1e-5 m
    jumps before the catch, where the nominal model's paths agree to 1e-7 m), which the ball's contact with the cup
    then amplifies; C MuJoCo is not itself that sensitive (its paths move by 0.003 mm with every joint's start
    velocity changed by 1e-6 rad/s)."""
    mp = uncertainty.ModelParams(0.0, 0.0, 0.0, None, 0.01)
    one = jax.tree.map(lambda a: a[0], draws(env, mp, 1))
    rng = np.random.default_rng(4)
    cases = [(jnp.asarray(rng.normal(0, 0.3, 7), jnp.float32), jnp.asarray(rng.normal(0, 2.0, 7), jnp.float32), False),
             (jnp.zeros(7, jnp.float32), 0.3 * one.friction * jnp.sin(jnp.arange(7.0)), True)]
    for qv, tau, hold in cases:
        out = {}
        for be in ("c", "mjx"):
            ph = physics.make(be, env, 0.01).with_model(one)

            def go(qv, tau, ph=ph, hold=hold):
                d0 = env.mjx_data0.replace(qvel=env.mjx_data0.qvel.at[:7].set(qv))
                d = d0 if ph.init is None else ph.init(d0)
                dk = ph.prepare(d)
                d = ph.advance(d, dk, tau + (ph.kinematics(dk).bias if hold else 0.0))
                return ph.kinematics(ph.prepare(d)).qd
            out[be] = np.asarray(jax.jit(go)(qv, tau))
        scale = max(np.abs(out["c"]).max(), 1.0)  # float32 rounding, as tests/test_physics_c.py holds the C path to
        np.testing.assert_allclose(out["mjx"], out["c"], rtol=0, atol=2e-6 * scale)
        assert np.abs(out["c"]).max() < 0.05 if hold else np.abs(out["c"]).max() > 0.1
    coupled, params, _ = policyfile.load_policy(policyfile.shipped("reproduce_b_best"))
    task = env_lib.noise(1.0, model=mp)
    keys = jax.random.split(jax.random.key(1_000_003), 4)
    out = {}
    for be in ("c", "mjx"):
        ro = build.policy_rollout(env, coupled, rollout_lib.RolloutConfig(), be, uncertain=True)
        out[be] = jax.jit(jax.vmap(lambda k, ro=ro: (lambda t: (t, env_lib.signals(env, t)))(
            ro(params, build.start(env, k, task, uncertain=True))[0])))(keys)
    (tc, sc), (tm, sm) = out["c"], out["mjx"]
    cup = np.abs(np.asarray(tc.cup_pos) - np.asarray(tm.cup_pos)).max()
    ball = np.abs(np.asarray(tc.ball_pos) - np.asarray(tm.ball_pos)).max()
    print(f"drawn friction, C vs MJX over 2 s: cup {1e3 * cup:.3f} mm, ball {1e3 * ball:.3f} mm")
    np.testing.assert_array_equal(np.asarray(sc.success), np.asarray(sm.success))
    assert cup < 5e-3 and ball < 2e-2  # (not the nominal model's bars: above)
