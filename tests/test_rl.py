"""Brax's PPO on the step-wise environment (mjx_ballcup/rl.py): the jax compatibility shim, the fresh-start reset,
a tiny PPO run."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_ballcup as mb
from mjx_ballcup import rl, stepenv

brax = pytest.importorskip("brax", reason="the rl extra (pip install -e '.[rl]') is not installed")


def test_device_put_replicated_is_jax_before_0_10():
    x = {"a": jnp.arange(6.0).reshape(2, 3), "b": jnp.int32(7)}
    out = rl._device_put_replicated(x, jax.local_devices())
    n = len(jax.local_devices())
    assert out["a"].shape == (n, 2, 3) and out["b"].shape == (n,)
    for i, shard in enumerate(sorted(out["a"].addressable_shards, key=lambda s: s.index[0].start)):
        assert shard.device == jax.local_devices()[i]
        np.testing.assert_array_equal(shard.data[0], x["a"])
    # pmap reads it as one copy per device
    np.testing.assert_array_equal(jax.pmap(lambda t: t["a"].sum() + t["b"])(out), [22.0] * n)
    rl.install_jax_compat()
    assert jax.device_put_replicated is not None
    with pytest.raises(ValueError, match="at least one device"):
        rl._device_put_replicated(x, [])


def test_finished_episodes_restart_from_fresh_starts():
    cfg = mb.default_config()
    env = stepenv.make_env(cfg, action="target")
    wrapped = rl.wrap_for_training(env, episode_length=3)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    s0 = jax.jit(wrapped.reset)(keys)
    step = jax.jit(wrapped.step)
    s = s0
    for _ in range(2):
        s = step(s, jnp.zeros((4, 9)))
    assert np.all(s.done == 0) and np.all(s.pipeline_state.step == 2)
    s = step(s, jnp.zeros((4, 9)))  # the episodes end and restart in this step
    assert np.all(s.done == 1) and np.all(s.pipeline_state.step == 0)
    ball0, ball = s0.pipeline_state.ball[:, 0], s.pipeline_state.ball[:, 0]
    assert float(jnp.min(jnp.linalg.norm(ball - ball0, axis=-1))) > 1e-4  # a fresh start, not the first one again
    np.testing.assert_allclose(s.obs, jax.vmap(env.reset)(jax.vmap(lambda k: jax.random.split(k)[1])(
        s0.info["rng"])).obs, atol=1e-6)  # the start the episode's key draws
    assert not np.array_equal(s.info["rng"], s0.info["rng"])
    s = step(s, jnp.zeros((4, 9)))
    assert np.all(s.done == 0) and np.all(s.pipeline_state.step == 1)
    assert wrapped.observation_size == env.observation_size and wrapped.action_size == 9
    with pytest.raises(ValueError, match="randomization_fn"):
        rl.wrap_for_training(env, 3, randomization_fn=lambda sys, rng: (sys, sys))


@pytest.mark.slow
def test_ppo_trains_at_tiny_sizes():
    cfg = mb.default_config()
    env = stepenv.make_env(cfg, reward="shaped")
    seen = []
    make_policy, params, metrics = rl.train_ppo(
        env, num_timesteps=3200, num_envs=8, batch_size=8, unroll_length=10, num_minibatches=2,
        num_updates_per_batch=1, num_evals=2, num_eval_envs=8, normalize_observations=True, seed=0,
        progress_fn=lambda n, m: seen.append(n))
    assert seen[0] == 0 and seen[-1] >= 3200
    for name in ("eval/episode_success", "eval/episode_return", "eval/episode_diverged", "eval/episode_reward"):
        assert np.isfinite(float(metrics[name])), name
    assert 0.0 <= float(metrics["eval/episode_success"]) <= 1.0
    policy = make_policy(params, deterministic=True)
    s = jax.jit(env.reset)(jax.random.PRNGKey(1))
    action, _ = jax.jit(policy)(s.obs[None], jax.random.PRNGKey(2))
    assert action.shape == (1, 3) and bool(jnp.all(jnp.abs(action) <= 1.0))
    assert dataclasses.is_dataclass(s)


@pytest.mark.slow
def test_sac_trains_at_tiny_sizes():
    env = stepenv.make_env(mb.default_config(), reward="shaped")
    make_policy, params, metrics = rl.train_sac(env, num_timesteps=4000, num_envs=8, batch_size=64,
                                                min_replay_size=256, max_replay_size=10_000, grad_updates_per_step=1,
                                                num_evals=2, num_eval_envs=8, normalize_observations=True, seed=0)
    assert 0.0 <= float(metrics["eval/episode_success"]) <= 1.0 and np.isfinite(float(metrics["eval/episode_reward"]))
    rows = rl.success_rows(mb.default_config(), rl.brax_policy(make_policy, params), (4.0,), num=4, seed=1, log=None,
                           reward="shaped")
    assert rows[0]["n"] == 4


def coupling_step_policy(env):
    """The learned coupling acting on the environment's observation (target actions): a stateful StepPolicy."""
    from mjx_ballcup import coupling

    coupled, params, _ = mb.load_policy("robust_learned")
    names = stepenv.observation_fields(env.config)
    iy, iv = names.index("ball_rel_x"), names.index("ball_rel_vel_x")
    home = jnp.asarray(env.task.cup_home_pos)

    def act(cstate, obs, key):
        cstate, t = coupling.step(coupled, params, cstate, obs[iy:iy + 3], obs[iv:iv + 3])
        return cstate, jnp.concatenate([t.pos - home, t.vel, t.acc])

    return rl.StepPolicy(init=lambda key: coupling.init_state(params.primitive), act=act)


@pytest.mark.slow  # 22 s: in the long set, so that the README's test command stays within 5 minutes
def test_a_step_policy_is_scored_on_the_evaluators_starts():
    """The coupling run step by step through rl.success_rows scores what mb.evaluate scores for it, start for start
    (the same held-out starts, the task's success, return and divergence)."""
    cfg = mb.default_config()
    env = stepenv.make_env(cfg, action="target")
    rows = rl.success_rows(cfg, coupling_step_policy(env), (5.0, 8.0), num=24, seed=7, name="learned", log=None,
                           action="target")
    ref = mb.evaluate("robust_learned", noise_scales=(5.0, 8.0), num=24, seed=7, log=None)
    for r, e in zip(rows, ref, strict=True):
        assert (r["noise_scale"], r["n"], r["successes"], r["diverged"]) == (e["noise_scale"], 24, e["successes"],
                                                                               e["diverged"])
        assert r["ci95"] == e["ci95"] and r["coupling"] == e["coupling"]
        np.testing.assert_allclose(r["mean_return"], e["mean_return"], rtol=1e-4)
    assert rows[1]["successes"] < 24  # 8x: not every start caught, so the counts say something
