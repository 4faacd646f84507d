"""PoWER on hand-made numbers and toy problems."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_ballcup import power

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
