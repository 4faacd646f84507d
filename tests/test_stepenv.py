"""The step-wise environment (mjx_ballcup/stepenv.py) against the episodic rollout of the same task: its steps replay
an episodic rollout's trajectory, its rewards sum to the task's return, its success and divergence are the task's."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_ballcup as mb
from mjx_ballcup import build, coupling, perception, physics, stepenv
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib
from mjx_ballcup.types import EffectorTarget, Policy, Task

NOISE = 4.0


def config(backend="c", **task):
    cfg = mb.default_config()
    return dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, backend=backend, **task))


@functools.cache
def learned():
    coupled, params, _ = mb.load_policy("robust_learned")
    return coupled, params


def episodic(cfg, policy, params, keys, perceived=False, params_axis=None):
    """The episodic rollouts of ``policy`` from the starts ``keys`` draw: (Trajectory, the targets, TaskSignals)."""
    task = env_lib.load()
    base = env_lib.make_task(task)
    rec = Task(arm=base.arm, observe=base.observe,
               record=lambda obs, kin, target, tau, d: (base.record(obs, kin, target, tau, d), target))
    ro = rollout_lib.make_rollout(physics.make(cfg.task.backend, task, cfg.rollout.control_dt), rec, policy,
                                  cfg.rollout)
    tp = env_lib.noise(NOISE, perception=cfg.perception_params())

    @jax.jit
    def run(params, keys):
        def one(params, key):
            start = build.start(task, key, tp, perceived)
            if perceived:
                return ro(perception.Sensed(params, start[1]), start[0])[0]
            return ro(params, start)[0]

        (traj, target) = jax.vmap(one, in_axes=(params_axis, 0))(params, keys)
        return traj, target, jax.vmap(lambda t: env_lib.signals(task, t))(traj)

    return run(params, keys)


def run_episodes(env, keys, xs, act, edit=None):
    """Reset on each of ``keys`` (``edit`` the state), then step ``env.episode_length`` times with ``act(state, k, x)
    -> (action, x)``, ``x`` that start's slice of ``xs`` (carried: a policy's state). Returns the cup's positions at
    states 0 .. T-1 (B, T, 3), the summed rewards (B,), the last states, the step each episode was first done at."""

    @jax.jit
    def run(keys, xs):
        def one(key, x):
            s = env.reset(key)
            s = s if edit is None else edit(s)

            def body(c, k):
                s, x, total, first = c
                a, x = act(s, k, x)
                pos = s.pipeline_state.kin.pos
                s = env.step(s, a)
                first = jnp.where((first < 0) & (s.done > 0), k, first)
                return (s, x, total + s.reward, first), pos

            (s, _, total, first), pos = jax.lax.scan(body, (s, x, jnp.float32(0), jnp.int32(-1)),
                                                     jnp.arange(env.episode_length))
            return pos, total, s, first

        return jax.vmap(one)(keys, xs)

    return run(keys, xs)


def target_actions(env, target):
    """The ``"target"`` actions that hand the law ``target``."""
    return jnp.concatenate([target.pos - jnp.asarray(env.task.cup_home_pos), target.vel, target.acc], axis=-1)


def replayed(s, k, acts):
    return acts[k], acts


def check_same_episode(env, traj, sig, pos, total, last, first, atol, nudged=()):
    """``nudged``: the replay's returns with every target moved by one float32 step (up, down): the return moves
    by that much from a rounding of the targets alone (up to 1.2e-4 of it measured on MJX with AVX-512), so the
    replay's return may differ from the episode's by twice that spread where it exceeds the 1e-4 bar."""
    np.testing.assert_allclose(pos, traj.cup_pos, atol=atol)
    ret, total = np.asarray(sig.ret), np.asarray(total)
    spread = np.max([np.abs(np.asarray(n) - total) for n in nudged], axis=0) if nudged else 0.0
    bar = np.maximum(1e-4 * np.abs(ret), 2 * spread) + 1e-8
    for got in (total, np.asarray(last.metrics["return"])):  # the rewards sum to the task's return
        assert np.all(np.abs(got - ret) <= bar), (got, ret, bar)
    np.testing.assert_array_equal(last.metrics["success"] > 0, np.asarray(sig.success))
    np.testing.assert_array_equal(first, np.where(sig.diverged, first, env.episode_length - 1))


def test_reset_and_step_jit_and_vmap():
    env = mb.make_env(mb.default_config())  # the front door: the main job's task, the auto backend (C on the CPU)
    assert mb.make_env is stepenv.make_env
    assert env.observation_size == len(stepenv.observation_fields(env.config)) == 33 and env.action_size == 3
    keys = jax.random.split(jax.random.key(0), 3)
    s = jax.jit(jax.vmap(env.reset))(keys)
    assert s.obs.shape == (3, 33) and s.reward.shape == (3,) and np.all(np.isfinite(s.obs))
    s1 = jax.jit(jax.vmap(env.step))(s, jnp.zeros((3, 3)))
    assert s1.obs.shape == (3, 33) and np.all(s1.done == 0) and np.all(s1.pipeline_state.step == 1)
    assert np.all(np.asarray(s1.obs[:, 0]) == np.float32(1.0 / env.episode_length))  # time over the duration
    one = jax.jit(env.step)(jax.jit(env.reset)(keys[0]), jnp.zeros(3))  # one instance, no vmap
    np.testing.assert_allclose(one.obs, s1.obs[0], atol=1e-6)
    # a raw uint32 key (as Brax passes) draws the same start as the typed key
    raw = jax.jit(env.reset)(jax.random.key_data(keys[1]))
    np.testing.assert_array_equal(raw.obs, s.obs[1])
    assert env.task is env_lib.load() and s.data is s.pipeline_state.data


@pytest.mark.parametrize("backend", ["c", pytest.param("mjx", marks=pytest.mark.slow)])
def test_target_actions_replay_the_episodic_rollout_and_its_signals(backend):
    cfg = config(backend)
    env = stepenv.make_env(cfg, action="target", noise_scale=NOISE)
    coupled, params = learned()
    keys = jax.random.split(jax.random.key(11), 6)
    traj, target, sig = episodic(cfg, coupling.make_policy(coupled, env_lib.external_variable), params, keys)
    acts = target_actions(env, target)
    pos, total, last, first = run_episodes(env, keys, acts, replayed)
    # the targets differ from the episodic ones only by the rounding of (pos - home) + home
    nudged = [run_episodes(env, keys, jnp.nextafter(acts, d), replayed)[1] for d in (jnp.inf, -jnp.inf)]
    check_same_episode(env, traj, sig, pos, total, last, first, atol=1e-6, nudged=nudged)
    assert np.all(np.asarray(sig.success))  # the learned coupling's catches, replayed


@pytest.mark.slow
def test_acceleration_actions_integrate_as_the_primitive_does():
    """Replaying the primitive's accelerations from its own start reproduces its rollout (the reference integrates
    the accelerations as the primitive integrates itself, up to float32 rounding)."""
    cfg = config()
    env = stepenv.make_env(cfg, noise_scale=NOISE)
    coupled, params = learned()
    keys = jax.random.split(jax.random.key(12), 4)
    traj, target, sig = episodic(cfg, coupling.make_policy(coupled, env_lib.external_variable), params, keys)
    start = jnp.stack([params.primitive.cup.start, jnp.zeros(3)])
    edit = lambda s: s.replace(pipeline_state=s.pipeline_state._replace(ref=start))  # noqa: E731
    assert float(jnp.max(jnp.abs(target.acc))) < env.config.accel_scale  # nothing clipped
    pos, total, last, first = run_episodes(env, keys, target.acc / env.config.accel_scale, replayed, edit)
    np.testing.assert_allclose(pos, traj.cup_pos, atol=1e-5)
    np.testing.assert_allclose(total, sig.ret, rtol=1e-3)
    np.testing.assert_array_equal(last.metrics["success"] > 0, np.asarray(sig.success))
    # from the cup's own start (the default) the reference starts 0.2 mm from the primitive's
    s0 = jax.jit(env.reset)(keys[0])
    np.testing.assert_allclose(s0.pipeline_state.ref[0], s0.pipeline_state.kin.pos)


@pytest.mark.slow
def test_the_coupling_closed_on_the_observation_is_the_episodic_coupling_behind_a_camera():
    """The learned coupling acting on the environment's observation (the ball through a camera with latency, noise,
    a 50 Hz rate and lost frames) steers the same rollout as the episodic coupling behind the same camera."""
    cfg = config(latency=0.03, ball_noise=0.002, camera_rate=50.0, frame_drop=0.1)
    env = stepenv.make_env(cfg, action="target", noise_scale=NOISE)
    coupled, params = learned()
    keys = jax.random.split(jax.random.key(13), 4)
    policy = env_lib.perceived(coupling.make_policy(coupled, env_lib.external_variable), cfg.rollout.control_dt)
    traj, _, sig = episodic(cfg, policy, params, keys, perceived=True)
    names = stepenv.observation_fields(env.config)
    iy, iv = names.index("ball_rel_x"), names.index("ball_rel_vel_x")
    home = jnp.asarray(env.task.cup_home_pos)

    def act(s, k, cstate):
        y, ydot = s.obs[iy:iy + 3], s.obs[iv:iv + 3]
        cstate, t = coupling.step(coupled, params, cstate, y, ydot)
        return jnp.concatenate([t.pos - home, t.vel, t.acc]), cstate

    c0 = jax.vmap(lambda _: coupling.init_state(params.primitive))(keys)
    pos, total, last, first = run_episodes(env, keys, c0, act)
    check_same_episode(env, traj, sig, pos, total, last, first, atol=1e-5)
    perfect, _, _ = episodic(config(), coupling.make_policy(coupled, env_lib.external_variable), params, keys)
    assert float(jnp.max(jnp.abs(perfect.cup_pos - traj.cup_pos))) > 1e-3  # the camera changed what it did


def test_wild_targets_diverge_as_the_task_says_and_return_zero():
    """Targets that saturate the arm, leave its reach, or neither: the environment ends the episodes the task calls
    diverged (at the step that makes them so) with rewards summing to 0, and scores the others as the task does."""
    cfg = config()
    env = stepenv.make_env(cfg, action="target", noise_scale=NOISE)
    task = env.task
    t = cfg.rollout.horizon
    k1, k2 = jax.random.split(jax.random.key(14))
    home = jnp.asarray(task.cup_home_pos)
    calm = 0.05 * jnp.sin(jnp.linspace(0, 6, t))[:, None] * jnp.ones(3)
    pos = jnp.stack([calm, calm, calm + jnp.where(jnp.arange(t) >= 50, 4.0, 0.0)[:, None] * jnp.array([1, 0, 0]),
                     calm, calm, calm])
    acc = jnp.zeros((6, t, 3)).at[3:].set(3000.0 * jax.random.normal(k1, (3, t, 3)))
    target = EffectorTarget(home + pos, jnp.zeros_like(pos), acc)
    keys = jax.random.split(k2, 6)
    replay_policy = Policy(init_fn=lambda p, o: jnp.int32(0),
                           step_fn=lambda i, o, p: (i + 1, EffectorTarget(p.pos[i], p.vel[i], p.acc[i])))
    traj, _, sig = episodic(cfg, replay_policy, target, keys, params_axis=0)
    assert bool(sig.diverged[2]) and int(np.sum(np.asarray(sig.diverged))) >= 2 and not bool(sig.diverged[0])
    pos_e, total, last, first = run_episodes(env, keys, target_actions(env, target), replayed)
    np.testing.assert_allclose(total, sig.ret, rtol=1e-4, atol=1e-8)
    np.testing.assert_array_equal(last.metrics["success"] > 0, np.asarray(sig.success))
    div, first = np.asarray(sig.diverged), np.asarray(first)
    np.testing.assert_array_equal(np.asarray(total)[div], 0.0)
    np.testing.assert_array_equal(first[~div], t - 1)  # done after the last step, not before
    assert int(first[2]) == 50  # the step whose target leaves the reach ends it
    assert np.all((first[3:] >= 0) & (first[3:] <= t - 1))  # saturated: judged at the end, if nothing came first
    ended = first < t - 1
    for b in np.flatnonzero(ended):  # the state up to the end is the episodic one
        np.testing.assert_allclose(pos_e[b, :first[b] + 1], traj.cup_pos[b, :first[b] + 1], atol=1e-6)


def test_divergence_cancels_what_was_given_and_the_shaped_reward_pulls_up():
    env = stepenv.make_env(config(), action="target", reward="shaped")
    s = jax.jit(env.reset)(jax.random.key(3))
    step = jax.jit(env.step)
    s1 = step(s, jnp.zeros(9))
    assert 0 < float(s1.reward) < 1.5 / env.episode_length  # the pull towards the rim, no catch
    hard = step(s, jnp.array([0, 0, 0, 0, 0, 0, 1e4, 0, 0]))  # a torque at its limit: the shaped cost
    assert float(hard.reward) < float(s1.reward) - 0.9 / env.episode_length and float(hard.done) == 0
    given = s1.replace(pipeline_state=s1.pipeline_state._replace(total=jnp.float32(0.25)))
    far = step(given, jnp.array([5.0, 0, 0, 0, 0, 0, 0, 0, 0]))  # a target beyond the reach
    assert float(far.reward) == -0.25 and float(far.done) == 1 and float(far.metrics["diverged"]) == 1
    assert float(far.metrics["return"]) == 0 and float(far.metrics["success"]) == 0


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="action must be one of"):
        stepenv.EnvConfig(action="torque")
    with pytest.raises(ValueError, match="reward must be one of"):
        stepenv.make_env(config(), reward="dense")
    with pytest.raises(ValueError, match="accel_scale must be > 0"):
        stepenv.EnvConfig(accel_scale=0.0)
    with pytest.raises(ValueError, match="noise_scale must be >= 0"):
        stepenv.EnvConfig(noise_scale=-1.0)
    with pytest.raises(TypeError, match="takes a mjx_ballcup Config"):
        stepenv.make_env({"task": {}})
    with pytest.raises(TypeError, match="unexpected keyword"):
        stepenv.make_env(config(), actions="target")
    env = stepenv.make_env(config())
    s = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"shape \(3,\) \('acceleration' actions\), got \(9,\)"):
        env.step(s, jnp.zeros(9))
