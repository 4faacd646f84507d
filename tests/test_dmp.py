"""Motor primitives against a NumPy loop of the same equations, invariances, and the coupling."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_ballcup import coupling, dmp

CFG = dmp.DMPConfig(num_kernels=25)
DT = 0.01


def numpy_dmp(w, start, goal, amp, tau, dt, steps, alpha_h, alpha_g, beta_g, c, h, extra=None):
    """Eqs. 6-9, written out independently: semi-implicit Euler, phase in closed form."""
    x = np.array(start, np.float64)
    v = np.zeros_like(x)
    xs = []
    for n in range(steps):
        t = n * dt
        z = np.exp(-tau * alpha_h * t)
        act = np.exp(-h * (z - c) ** 2)
        psi = act / act.sum()
        f = (psi @ w) * z + (0 if extra is None else extra[n])
        vdot = tau * alpha_g * (beta_g * (goal - x) - v) + tau * ((goal - start) + amp) * f
        xs.append(x.copy())
        v = v + dt * vdot
        x = x + dt * tau * v
    return np.array(xs)


@pytest.fixture(scope="module")
def integrate_fn():
    return jax.jit(lambda p: dmp.integrate(CFG, p, DT, 150))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jitted_dmp_matches_numpy_loop(integrate_fn, seed):
    rng = np.random.default_rng(seed)
    p = dmp.DMPParams(w=jnp.asarray(rng.normal(0, 50, (25, 3)), jnp.float32),
                      start=jnp.asarray(rng.normal(0, 0.3, 3), jnp.float32),
                      goal=jnp.asarray(rng.normal(0, 0.3, 3), jnp.float32),
                      amp=jnp.asarray(rng.uniform(0.5, 1.5, 3), jnp.float32), tau=jnp.float32(1 / 1.5))
    x, xd, xdd = integrate_fn(p)
    c, h = CFG.centers_widths()
    ref = numpy_dmp(*(np.asarray(a, np.float64) for a in p), DT, 150, CFG.alpha_h, CFG.alpha_g, CFG.beta_g,
                    c.astype(np.float64), h.astype(np.float64))
    scale = np.abs(ref).max()
    np.testing.assert_allclose(np.asarray(x), ref, atol=2e-5 * max(scale, 1.0))
    # velocities are consistent with positions through the integrator
    np.testing.assert_allclose(np.diff(np.asarray(x), axis=0), DT * np.asarray(xd)[1:], atol=1e-5)


def test_converges_to_goal_and_moved_goal_is_reached(integrate_fn):
    rng = np.random.default_rng(5)
    p = dmp.DMPParams(w=jnp.asarray(rng.normal(0, 30, (25, 3)), jnp.float32), start=jnp.zeros(3),
                      goal=jnp.array([0.3, -0.2, 0.1]), amp=jnp.ones(3), tau=jnp.float32(1.0))
    long = jax.jit(lambda p: dmp.integrate(CFG, p, DT, 400))
    for goal in ([0.3, -0.2, 0.1], [-0.5, 0.4, 0.2]):
        x, _, _ = long(p._replace(goal=jnp.array(goal)))
        assert np.abs(np.asarray(x[-1]) - goal).max() < 1e-3
    # as the phase decays, the error to the goal decays
    x, _, _ = long(p)
    err = np.linalg.norm(np.asarray(x) - np.asarray(p.goal), axis=1)
    assert err[350:].max() < err[150:200].max()


def test_tau_replays_the_same_path_in_scaled_time():
    rng = np.random.default_rng(7)
    base = dmp.DMPParams(w=jnp.asarray(rng.normal(0, 30, (25, 3)), jnp.float32), start=jnp.zeros(3),
                         goal=jnp.array([0.2, 0.1, -0.1]), amp=jnp.ones(3), tau=jnp.float32(1.0))
    # the same path at half the speed: tau / 2 with twice the steps; use fine steps so Euler error is small
    fast = jax.jit(lambda p: dmp.integrate(CFG, p, 0.001, 1500))(base)[0]
    slow = jax.jit(lambda p: dmp.integrate(CFG, p, 0.001, 3000))(base._replace(tau=jnp.float32(0.5)))[0]
    np.testing.assert_allclose(np.asarray(slow)[::2], np.asarray(fast), atol=2e-3)


def _coupled_setup(num_kernels=25, m=5):
    cfg = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=num_kernels), num_coupling_kernels=m)
    rng = np.random.default_rng(11)
    cup = dmp.DMPParams(w=jnp.zeros((num_kernels, 3)), start=jnp.array([0.4, 0.0, 1.1]),
                        goal=jnp.array([0.45, 0.0, 1.2]), amp=jnp.ones(3), tau=jnp.float32(1 / 1.5))
    ybar = dmp.DMPParams(w=jnp.asarray(rng.normal(0, 10, (num_kernels, 3)), jnp.float32),
                         start=jnp.array([0.0, 0.0, -0.4]), goal=jnp.array([0.0, 0.0, 0.03]), amp=jnp.ones(3),
                         tau=jnp.float32(1 / 1.5))
    w = jnp.asarray(rng.normal(0, 30, (num_kernels, 3)), jnp.float32)
    return cfg, coupling.Primitive(cup=cup, ybar=ybar), w, rng


def _run_coupled(cfg, params, ys, yds):
    def body(state, inp):
        y, yd = inp
        state, target = coupling.step(cfg, params, state, y, yd)
        return state, (target.pos, state.ybar.x)

    return jax.lax.scan(body, coupling.init_state(params.primitive), (ys, yds))[1]


def test_zero_coupling_or_y_equal_ybar_is_the_uncoupled_primitive():
    cfg, prim, w, rng = _coupled_setup()
    run = jax.jit(lambda p, ys, yds: _run_coupled(cfg, p, ys, yds))
    uncoupled = np.asarray(dmp.integrate(cfg.dmp, prim.cup._replace(w=w), cfg.control_dt, 150)[0])
    ys = jnp.asarray(rng.normal(0, 0.1, (150, 3)), jnp.float32)
    yds = jnp.asarray(rng.normal(0, 1.0, (150, 3)), jnp.float32)
    zero = coupling.PolicyParams(coupling.zero_coupling(cfg, w), prim)
    np.testing.assert_allclose(np.asarray(run(zero, ys, yds)[0]), uncoupled, atol=1e-6)
    # y = ybar (and ydot = ybardot): a non-zero coupling has no effect
    rand = zero.weights._replace(kappa=jnp.asarray(rng.normal(0, 5, zero.weights.kappa.shape), jnp.float32),
                                 delta=jnp.asarray(rng.normal(0, 5, zero.weights.delta.shape), jnp.float32))
    ybar_x, _, _ = dmp.integrate(cfg.dmp, prim.ybar, cfg.control_dt, 150)
    ybar_dot = dmp.integrate(cfg.dmp, prim.ybar, cfg.control_dt, 150)[1]
    pos, ybar_seen = run(coupling.PolicyParams(rand, prim), ybar_x, ybar_dot)
    np.testing.assert_allclose(np.asarray(ybar_seen)[:-1], np.asarray(ybar_x)[1:], atol=1e-6)
    np.testing.assert_allclose(np.asarray(pos), uncoupled, atol=1e-6)


def test_coupling_responds_with_the_sign_and_size_of_the_equation():
    cfg, prim, w, _ = _coupled_setup()
    weights = coupling.zero_coupling(cfg, w)
    kappa = np.zeros(weights.kappa.shape, np.float32)
    kappa[:, 0, 0] = 2.0  # x of the cup couples to x of y
    delta = np.zeros(weights.delta.shape, np.float32)
    delta[:, 1, 1] = -3.0
    params = coupling.PolicyParams(weights._replace(kappa=jnp.asarray(kappa), delta=jnp.asarray(delta)), prim)
    state = coupling.init_state(prim)
    ybar = state.ybar.x
    dy = jnp.array([0.05, 0.0, 0.0])
    ddy = jnp.array([0.0, 0.1, 0.0])
    _, base = coupling.step(cfg, coupling.PolicyParams(weights, prim), state, ybar, jnp.zeros(3))
    _, t = coupling.step(cfg, params, state, ybar + dy, ddy)
    scale = np.asarray(prim.cup.tau**2 * ((prim.cup.goal - prim.cup.start) + prim.cup.amp))
    expected = scale * np.array([2.0 * 0.05, -3.0 * 0.1, 0.0])  # normalised kernels sum to one
    np.testing.assert_allclose(np.asarray(t.acc - base.acc), expected, rtol=1e-4, atol=1e-7)


def test_hand_tuned_coupling_gives_the_stated_gains():
    cfg, prim, w, _ = _coupled_setup()
    weights = coupling.hand_tuned(cfg, prim, w, kp=20.0, kd=4.0)
    params = coupling.PolicyParams(weights, prim)
    state = coupling.init_state(prim)
    _, base = coupling.step(cfg, coupling.PolicyParams(coupling.zero_coupling(cfg, w), prim), state,
                            state.ybar.x, jnp.zeros(3))
    _, t = coupling.step(cfg, params, state, state.ybar.x + jnp.array([0.01, -0.02, 0.5]), jnp.array([0.1, 0, 0]))
    np.testing.assert_allclose(np.asarray(t.acc - base.acc), [20 * 0.01 + 4 * 0.1, 20 * -0.02, 0.0], atol=1e-5)


def test_a_coupling_equal_on_its_kernels_carries_over_to_any_number_of_them():
    import dataclasses

    cfg, prim, w, rng = _coupled_setup()
    weights = coupling.hand_tuned(cfg, prim, w, kp=(150.0, 60.0, -5.0), kd=(0.0, 1.0, 5.0))
    for m in (1, 12, 25):
        other = dataclasses.replace(cfg, num_coupling_kernels=m)
        moved = coupling.with_kernels(other, weights)
        assert moved.kappa.shape == (m, 3, 3)
        for x, y in zip(moved, coupling.hand_tuned(other, prim, w, kp=(150.0, 60.0, -5.0), kd=(0.0, 1.0, 5.0)),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # the PD coupling on m kernels itself
        for z in (1.0, 0.5, 0.05, 1e-3):  # the same correction at every phase
            y, ybar, yd, ybd = (jnp.asarray(rng.normal(0, 0.1, 3), jnp.float32) for _ in range(4))
            np.testing.assert_allclose(np.asarray(coupling.coupling_term(other, moved, z, y, ybar, yd, ybd)),
                                       np.asarray(coupling.coupling_term(cfg, weights, z, y, ybar, yd, ybd)),
                                       rtol=1e-5, atol=1e-6)
    assert coupling.with_kernels(cfg, weights) is weights
    with pytest.raises(ValueError, match="differs between them"):  # an onset: not the same function on 12
        coupling.with_kernels(dataclasses.replace(cfg, num_coupling_kernels=12),
                              coupling.hand_tuned(cfg, prim, w, kp=150.0, t_on=0.3))


def test_flat_view_round_trips_with_groups():
    cfg, prim, w, _ = _coupled_setup()
    weights = coupling.hand_tuned(cfg, prim, w)
    vec, unravel, group = coupling.flatten(weights)
    assert vec.shape == group.shape == (25 * 3 + 2 * 5 * 3 * 3,)
    back = unravel(vec)
    for a, b in zip(back, weights):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(vec)[group == 0], np.asarray(w).ravel())
    assert (group == 1).sum() == (group == 2).sum() == 45


def test_policy_vmapped_over_256_parameter_sets_compiles_once():
    from mjx_ballcup.env import Observation, external_variable

    cfg, prim, w, rng = _coupled_setup(num_kernels=91, m=11)
    policy = coupling.make_policy(cfg, external_variable)
    @chex.assert_max_traces(n=1)
    def run(weights, obs_seq):
        params = coupling.PolicyParams(weights, prim)
        state = policy.init_fn(params, jax.tree.map(lambda a: a[0], obs_seq))
        return jax.lax.scan(lambda s, o: policy.step_fn(s, o, params), state, obs_seq)[1].pos

    fn = jax.jit(jax.vmap(run, in_axes=(0, None)))
    base = coupling.zero_coupling(cfg, w)
    batch = jax.tree.map(lambda a: a + 0.01 * jax.random.normal(jax.random.key(0), (256,) + a.shape), base)
    obs = Observation(time=jnp.arange(50) * 0.01, cup_pos=jnp.zeros((50, 3)), cup_vel=jnp.zeros((50, 3)),
                      ball_pos=jnp.asarray(rng.normal(0, 0.1, (50, 3)), jnp.float32), ball_vel=jnp.zeros((50, 3)))
    out1 = fn(batch, obs)
    out2 = fn(jax.tree.map(lambda a: a * 1.1, batch), obs)
    assert out1.shape == (256, 50, 3) and np.all(np.isfinite(np.asarray(out2)))  # the second call: no trace


def test_config_validation():
    with pytest.raises(ValueError, match="M <= N"):
        coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=5), num_coupling_kernels=6)
    with pytest.raises(ValueError, match="num_kernels"):
        dmp.DMPConfig(num_kernels=1)


def test_pd_coupling_per_axis_gains_and_onset_match_a_numpy_loop():
    """Per-axis gains (z included), an onset, traced under jit: the correction equals kp_k dy_k + kd_k ddy_k on
    the kernels centred after t_on and nothing before (checked against the gains computed in a NumPy loop)."""
    cfg, prim, w, _ = _coupled_setup()
    kp, kd, t_on = np.array([150.0, 90.0, -30.0]), np.array([2.0, 0.0, 1.0]), 0.3
    weights = jax.jit(lambda a, b, c: coupling.hand_tuned(cfg, prim, w, kp=a, kd=b, t_on=c))(kp, kd, t_on)
    cdmp = cfg.coupling_dmp
    centers, _ = cdmp.centers_widths()
    tau = float(prim.cup.tau)
    scale = np.asarray(tau**2 * ((prim.cup.goal - prim.cup.start) + prim.cup.amp))
    kappa = np.zeros(weights.kappa.shape)
    for j in range(cfg.num_coupling_kernels):
        if -np.log(centers[j]) / (cdmp.alpha_h * tau) >= t_on:
            for a in range(3):
                kappa[j, a, a] = kp[a] / scale[a]
    np.testing.assert_allclose(np.asarray(weights.kappa), kappa, rtol=1e-6)
    assert 0 < np.count_nonzero(kappa[:, 0, 0]) < cfg.num_coupling_kernels  # the onset switches some kernels off
    with pytest.raises(ValueError, match="one per axis"):
        coupling.hand_tuned(cfg, prim, w, kp=np.ones(2))
