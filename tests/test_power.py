"""PoWER on hand-made numbers and toy problems."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_ballcup import dmp
from mjx_ballcup.strategies import power

CFG = power.PowerConfig(num_dims=3, num_samples=4, buffer_size=3)


def test_update_equals_the_formula_on_hand_made_numbers():
    cfg = power.PowerConfig(num_dims=2, num_samples=3, buffer_size=3)
    state = power.init(cfg, jnp.array([1.0, -1.0]))
    samples = jnp.array([[1.5, -1.0], [0.0, 0.0], [1.0, -3.0]])
    returns = np.array([0.2, 0.5, 0.3])
    new, m = power.tell(cfg, state, samples, power.log_returns(returns))
    eps = np.asarray(samples) - np.array([1.0, -1.0])
    expected = np.array([1.0, -1.0]) + (eps * returns[:, None]).sum(0) / returns.sum()
    np.testing.assert_allclose(np.asarray(new.mean), expected, rtol=1e-6)
    assert not bool(m.all_zero)


def test_scaling_the_returns_leaves_the_update_unchanged():
    state = power.init(CFG, jnp.zeros(3))
    samples = power.ask(jax.random.key(0), CFG, state, power.PowerParams(sigma=jnp.ones(3)))
    r = jnp.array([0.1, 0.7, 0.05, 0.3])
    a, _ = power.tell(CFG, state, samples, power.log_returns(r))
    for c in (1e-30, 3.0, 1e20):
        b, _ = power.tell(CFG, state, samples, jnp.log(r) + np.log(c))
        np.testing.assert_allclose(np.asarray(a.mean), np.asarray(b.mean), rtol=1e-5, atol=1e-7)


def test_underflowing_returns_still_update_from_log_returns():
    state = power.init(CFG, jnp.zeros(3))
    samples = jnp.eye(4, 3)
    log_r = jnp.array([-200.0, -150.0, -300.0, -np.inf])  # exp() of each is 0 in float32
    new, m = power.tell(CFG, state, samples, log_r)
    assert not bool(m.all_zero) and np.all(np.isfinite(np.asarray(new.mean)))
    np.testing.assert_allclose(np.asarray(new.mean), [0.0, 1.0, 0.0], atol=1e-6)  # dominated by -150


def test_a_single_nonzero_return_moves_theta_onto_that_sample():
    state = power.init(CFG, jnp.zeros(3))
    samples = jnp.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0], [0.5, 0.5, 0.5]])
    new, _ = power.tell(CFG, state, samples, power.log_returns(jnp.array([0.0, 0.4, 0.0, 0.0])))
    np.testing.assert_allclose(np.asarray(new.mean), [4.0, 5.0, 6.0])


def test_all_zero_returns_do_not_move_and_say_so():
    state = power.init(CFG, jnp.array([1.0, 2.0, 3.0]))
    new, m = power.tell(CFG, state, jnp.ones((4, 3)), power.log_returns(jnp.zeros(4)))
    assert bool(m.all_zero)
    np.testing.assert_array_equal(np.asarray(new.mean), [1.0, 2.0, 3.0])


def test_negative_returns_are_an_error_also_under_jit():
    with pytest.raises(ValueError, match="non-negative returns"):
        power.log_returns(jnp.array([0.1, -0.2]))
    with pytest.raises(Exception, match="non-negative returns"):
        jax.block_until_ready(jax.jit(power.log_returns)(jnp.array([0.1, -0.2])))


def test_the_buffer_keeps_the_best_k_across_iterations():
    state = power.init(CFG, jnp.zeros(3))
    state, _ = power.tell(CFG, state, jnp.arange(12.0).reshape(4, 3), jnp.log(jnp.array([0.9, 0.1, 0.2, 0.3])))
    state, _ = power.tell(CFG, state, -jnp.arange(12.0).reshape(4, 3), jnp.log(jnp.array([0.05, 0.5, 0.01, 0.8])))
    np.testing.assert_allclose(np.exp(np.asarray(state.buffer_log_ret)), [0.9, 0.8, 0.5], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(state.buffer_theta), [[0, 1, 2], [-9, -10, -11], [-3, -4, -5]])
    # exploration re-expressed relative to the current theta: the update is the weighted buffer mean
    w = np.array([0.9, 0.8, 0.5]) / 2.2
    np.testing.assert_allclose(np.asarray(state.mean), w @ np.asarray(state.buffer_theta), rtol=1e-5)


def test_converges_on_a_quadratic_and_compiles_once():
    cfg = power.PowerConfig(num_dims=5, num_samples=8, buffer_size=10)
    target = jnp.array([0.5, -1.0, 2.0, 0.0, 1.5])
    params = power.PowerParams(sigma=jnp.full(5, 0.5))
    traces = []

    @jax.jit
    def iteration(state, key):
        traces.append(1)
        samples = power.ask(key, cfg, state, params)
        log_r = -jnp.sum((samples - target) ** 2, axis=1)  # R = exp(-|theta - theta*|^2)
        return power.tell(cfg, state, samples, log_r)

    state = power.init(cfg, jnp.zeros(5))
    start = float(jnp.linalg.norm(state.mean - target))
    for key in jax.random.split(jax.random.key(0), 200):
        state, _ = iteration(state, key)
    assert len(traces) == 1
    assert float(jnp.linalg.norm(state.mean - target)) < 0.1 * start
    # the same run under lax.scan gives the same result
    scanned, _ = jax.lax.scan(lambda s, k: iteration.__wrapped__(s, k), power.init(cfg, jnp.zeros(5)),
                              jax.random.split(jax.random.key(0), 200))
    np.testing.assert_allclose(np.asarray(scanned.mean), np.asarray(state.mean), rtol=1e-5, atol=1e-6)


def test_config_and_shape_errors():
    with pytest.raises(ValueError, match=">= 1"):
        power.PowerConfig(num_dims=0, num_samples=1)
    with pytest.raises(ValueError, match="shape"):
        power.init(CFG, jnp.zeros(4))


def test_without_history_only_this_iteration_counts():
    cfg = power.PowerConfig(num_dims=3, num_samples=4, buffer_size=3, reuse_history=False)
    state = power.init(cfg, jnp.zeros(3))
    state, _ = power.tell(cfg, state, jnp.ones((4, 3)), jnp.log(jnp.array([0.9, 0.9, 0.9, 0.9])))
    samples = jnp.array([[2.0, 0, 0], [0, 2.0, 0], [0, 0, 2.0], [1.0, 1.0, 1.0]])
    new, _ = power.tell(cfg, state, samples, jnp.log(jnp.array([0.0, 0.01, 0.0, 0.0])))
    np.testing.assert_allclose(np.asarray(new.mean), [0.0, 2.0, 0.0])  # the old 0.9s are forgotten


# ------------------------------------------------------------------------------- time-varying update


def _numpy_time_varying(mean, samples, rewards, basis):
    """theta_j + sum_i eps_ij sum_t W_j(t) Q_i(t) / sum_i sum_t W_j(t) Q_i(t), Q_i(t) = sum_{s>=t} r_i(s)."""
    q = np.cumsum(rewards[:, ::-1], axis=1)[:, ::-1]  # (S, T)
    a = q @ basis  # (S, D)
    eps = samples - mean
    return mean + (a * eps).sum(0) / a.sum(0)


def test_time_varying_update_equals_the_formula():
    rng = np.random.default_rng(0)
    cfg = power.PowerConfig(num_dims=4, num_samples=5, buffer_size=5)
    mean = rng.normal(size=4).astype(np.float32)
    samples = (mean + rng.normal(size=(5, 4))).astype(np.float32)
    rewards = rng.uniform(size=(5, 6)) * (rng.uniform(size=(5, 6)) < 0.5)
    rewards[:, 0] += 0.01  # every rollout earns something
    basis = rng.uniform(0.05, 1.0, size=(6, 4))
    log_q = power.time_varying_log_q(jnp.log(jnp.asarray(rewards, jnp.float32)), jnp.log(jnp.asarray(basis)))
    new, _ = power.tell(cfg, power.init(cfg, mean), jnp.asarray(samples), jnp.log(jnp.asarray(rewards.sum(1))),
                        log_q)
    np.testing.assert_allclose(np.asarray(new.mean), _numpy_time_varying(mean, samples, rewards, basis),
                               rtol=1e-5, atol=1e-6)


def test_time_varying_gives_no_credit_for_rewards_before_a_parameter_acted():
    cfg = power.PowerConfig(num_dims=2, num_samples=2, buffer_size=2)
    basis = jnp.log(jnp.array([[1.0, 0.0], [0.0, 1.0]]))  # parameter 0 acts at t=0, parameter 1 at t=1
    samples = jnp.array([[1.0, 1.0], [-1.0, -1.0]])
    log_r = jnp.log(jnp.array([[0.5, 0.0], [0.0, 0.2]]))  # rollout 0 earns at t=0, rollout 1 at t=1
    log_q = power.time_varying_log_q(log_r, basis)
    new, _ = power.tell(cfg, power.init(cfg, jnp.zeros(2)), samples, jax.nn.logsumexp(log_r, axis=1), log_q)
    # parameter 0 acted before both rewards: weights 0.5, 0.2; parameter 1 only before rollout 1's reward
    np.testing.assert_allclose(np.asarray(new.mean), [(0.5 - 0.2) / 0.7, -1.0], rtol=1e-6)


def test_time_varying_with_a_final_reward_and_flat_basis_is_the_episodic_update():
    cfg = power.PowerConfig(num_dims=3, num_samples=4, buffer_size=6)
    state = power.init(cfg, jnp.zeros(3))
    samples = power.ask(jax.random.key(1), cfg, state, power.PowerParams(sigma=jnp.ones(3)))
    log_ret = jnp.array([-300.0, -120.0, -150.0, -np.inf])  # underflows in linear space
    log_r = jnp.full((4, 7), -jnp.inf).at[:, -1].set(log_ret)
    log_q = power.time_varying_log_q(log_r, jnp.zeros((7, 3)))
    a, _ = power.tell(cfg, state, samples, log_ret)
    b, _ = power.tell(cfg, state, samples, log_ret, log_q)
    np.testing.assert_allclose(np.asarray(b.mean), np.asarray(a.mean), rtol=1e-5, atol=1e-6)
    # P initial conditions per sample: Q(t) is their mean
    log_q_p = power.time_varying_log_q(jnp.stack([log_r, log_r - 2.0], axis=1), jnp.zeros((7, 3)))
    np.testing.assert_allclose(np.asarray(log_q_p - log_q)[1:3], np.log((1 + np.exp(-2.0)) / 2), rtol=1e-5)


def test_time_varying_shape_errors():
    with pytest.raises(ValueError, match="same T"):
        power.time_varying_log_q(jnp.zeros((2, 5)), jnp.zeros((4, 3)))
    cfg = power.PowerConfig(num_dims=3, num_samples=2, buffer_size=2)
    with pytest.raises(ValueError, match="log_q must have shape"):
        power.tell(cfg, power.init(cfg, jnp.zeros(3)), jnp.zeros((2, 3)), jnp.zeros(2), jnp.zeros((2, 4)))


def test_kernel_log_basis_is_the_diagonal_of_the_projection():
    phi = jnp.array([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]]) * 0.3  # a common factor (the phase z) cancels
    w = np.exp(np.asarray(dmp.kernel_log_basis(jnp.log(phi))))
    p = np.asarray(phi)
    expected = np.stack([np.diag(np.outer(r, r) / (r @ r)) for r in p])
    np.testing.assert_allclose(w, expected, rtol=1e-5)


# ------------------------------------------------------------------------------- variance adaptation


def test_variance_adaptation_on_hand_made_numbers():
    cfg = power.PowerConfig(num_dims=3, num_samples=3, buffer_size=3, adapt_variance=True)
    params = power.PowerParams(sigma=jnp.array([1.0, 0.0, 1.0]), sigma_floor=jnp.float32(0.25),
                               sigma_rate=jnp.float32(0.5))
    samples = jnp.array([[0.4, 5.0, 0.01], [-0.2, 5.0, -0.01], [0.1, 5.0, 0.0]])
    r = np.array([0.5, 0.25, 0.25])
    state = power.init(cfg, jnp.zeros(3))._replace(sigma_scale=jnp.array([0.5, 1.0, 0.3]))
    new, m = power.tell(cfg, state, samples, jnp.log(jnp.asarray(r)), params=params)
    spread2 = r @ np.asarray(samples) ** 2
    expected0 = np.sqrt(0.5 * 0.5**2 + 0.5 * spread2[0])
    expected2 = max(np.sqrt(0.5 * 0.3**2 + 0.5 * spread2[2]), 0.25)  # the floor holds
    # dimension 1 has sigma 0 (frozen): its scale stays
    np.testing.assert_allclose(np.asarray(new.sigma_scale), [expected0, 1.0, expected2], rtol=1e-5)
    draws = power.ask(jax.random.key(0), cfg, new, params)
    assert np.all(np.asarray(draws[:, 1]) == np.asarray(new.mean[1]))
    with pytest.raises(ValueError, match="needs the PowerParams"):
        power.tell(cfg, new, samples, jnp.log(jnp.asarray(r)))
    with pytest.raises(ValueError, match="num_samples >= 2"):
        power.PowerConfig(num_dims=3, num_samples=1, adapt_variance=True)


def _quadratic_error(adapt, seed, iterations=150):
    cfg = power.PowerConfig(num_dims=5, num_samples=8, buffer_size=10, adapt_variance=adapt)
    target = jnp.array([0.5, -1.0, 2.0, 0.0, 1.5])
    params = power.PowerParams(sigma=jnp.full(5, 0.5), sigma_floor=jnp.float32(0.01))

    def iteration(state, key):
        samples = power.ask(key, cfg, state, params)
        return power.tell(cfg, state, samples, -jnp.sum((samples - target) ** 2, axis=1), params=params)

    state, m = jax.lax.scan(iteration, power.init(cfg, jnp.zeros(5)),
                            jax.random.split(jax.random.key(seed), iterations))
    return float(jnp.linalg.norm(state.mean - target)), np.asarray(m.mean_sigma_scale)


def test_variance_adaptation_shrinks_sigma_and_converges_closer():
    fixed = [_quadratic_error(False, s)[0] for s in range(4)]
    adapted = [_quadratic_error(True, s) for s in range(4)]
    assert all(scale[-1] < 0.5 for _, scale in adapted)  # sigma shrank as the policy converged
    assert all(np.all(scale <= 1.0) and np.all(scale >= 0.01) for _, scale in adapted)
    print(f"mean final distance to the optimum: adapted {np.mean([e for e, _ in adapted]):.3f}, "
          f"fixed sigma {np.mean(fixed):.3f}")
    assert np.mean([e for e, _ in adapted]) < 0.5 * np.mean(fixed)


# ------------------------------------------------------------------------------------ sigma decay


def test_sigma_decay_on_hand_made_numbers():
    """sigma_scale after n updates is max(d^n, floor), the exploration drawn with it; d = 1 changes nothing."""
    cfg = power.PowerConfig(num_dims=2, num_samples=4, buffer_size=4)
    params = power.PowerParams(sigma=jnp.array([2.0, 0.5]), sigma_floor=jnp.float32(0.3),
                               sigma_decay=jnp.float32(0.8))
    state = power.init(cfg, jnp.zeros(2))
    expected = [0.8, 0.64, 0.512, 0.4096, 0.32768, 0.3, 0.3]
    for n, e in enumerate(expected):
        key = jax.random.key(n)
        samples = power.ask(key, cfg, state, params)
        eps = jax.random.normal(key, (4, 2)) * jnp.array([2.0, 0.5]) * state.sigma_scale
        np.testing.assert_allclose(np.asarray(samples), np.asarray(state.mean + eps), rtol=1e-6)
        state, m = power.tell(cfg, state, samples, -jnp.sum(samples**2, axis=1), params=params)
        np.testing.assert_allclose(np.asarray(state.sigma_scale), [e, e], rtol=1e-6)
        np.testing.assert_allclose(float(m.mean_sigma_scale), e, rtol=1e-6)
    const = params._replace(sigma_decay=jnp.float32(1.0))
    s0 = power.init(cfg, jnp.zeros(2))
    samples = power.ask(jax.random.key(0), cfg, s0, const)
    a, _ = power.tell(cfg, s0, samples, -jnp.sum(samples**2, axis=1), params=const)
    b, _ = power.tell(cfg, s0, samples, -jnp.sum(samples**2, axis=1))  # no params: the plain update
    chex.assert_trees_all_equal(a, b)
    with pytest.raises(ValueError, match="sigma_decay"):
        power.Config(sigma_decay=0.0)
    with pytest.raises(ValueError, match="sigma_decay"):
        power.Config(sigma_decay=1.5)


def test_sigma_decay_settles_closer_on_a_noisy_quadratic():
    """With noisy returns the constant-sigma mean keeps random-walking; the decayed one settles nearer the optimum."""
    cfg = power.PowerConfig(num_dims=5, num_samples=8, buffer_size=8, reuse_history=False)
    target = jnp.array([0.5, -1.0, 2.0, 0.0, 1.5])

    @jax.jit
    @functools.partial(jax.vmap, in_axes=(None, 0))
    def final_error(decay, key):
        params = power.PowerParams(sigma=jnp.full(5, 0.5), sigma_floor=jnp.float32(0.05), sigma_decay=decay)

        def iteration(state, key):
            k1, k2 = jax.random.split(key)
            samples = power.ask(k1, cfg, state, params)
            noisy = -jnp.sum((samples - target) ** 2, axis=1) + 2.0 * jax.random.normal(k2, (8,))
            return power.tell(cfg, state, samples, noisy, params=params)

        state, _ = jax.lax.scan(iteration, power.init(cfg, jnp.zeros(5)), jax.random.split(key, 300))
        return jnp.linalg.norm(state.mean - target)

    keys = jnp.stack([jax.random.key(s) for s in range(6)])
    fixed = float(jnp.median(final_error(jnp.float32(1.0), keys)))
    decayed = float(jnp.median(final_error(jnp.float32(0.98), keys)))
    assert decayed < 0.8 * fixed, (decayed, fixed)  # measured: 0.71 vs 1.11
