"""Brax's step-based trainers (PPO, SAC) on the step-wise environment (:mod:`mjx_ballcup.stepenv`): the optional extra
``pip install -e ".[rl]"``.

    from mjx_ballcup import rl, stepenv
    env = stepenv.make_env(cfg, reward="shaped")
    make_policy, params, metrics = rl.train_ppo(env, num_timesteps=..., num_envs=..., ...)  # brax's own arguments

Measured with brax 0.14.2 beside jax 0.10.2 (the ``rl`` extra pins it): brax's trainers call
``jax.device_put_replicated``, which jax 0.10 removed; :func:`install_jax_compat` supplies it again (a copy of the
value per device, stacked on a leading axis and laid over the devices, which is what ``jax.pmap`` reads), the only
change, made in this one place before a trainer runs. The environment reaches brax unchanged: its ``State`` is brax's
(``pipeline_state``, ``obs``, ``reward``, ``done``, ``metrics``, ``info``), so brax's wrappers run on it.

Brax's own auto-reset returns a finished episode to the start that episode had (each of ``num_envs`` slots replays one
start for the whole run); on a task whose difficulty is the spread of its starts that trains on ``num_envs`` starts
only. :func:`wrap_for_training` (what :func:`train_ppo` hands brax) resets a finished episode to a fresh start drawn
from its own key, as the episodic learners draw fresh starts every iteration.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

BRAX_VERSION = "0.14.2"  # the brax these functions were checked with (pyproject's rl extra)
_POLICY_TAG = 0x706F6C  # "pol": a stochastic policy's key in an evaluation episode, folded into its start's key


def _device_put_replicated(x, devices):
    """jax < 0.10's ``device_put_replicated``: ``x`` copied to each of ``devices``, stacked on a new leading axis."""
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated needs at least one device")
    mesh = jax.sharding.Mesh(np.array(devices), ("replica",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("replica"))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


def install_jax_compat() -> None:
    """Give jax back the ``device_put_replicated`` that brax's trainers call (once; a jax that has it keeps its own)."""
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = _device_put_replicated


def wrap_for_training(env, episode_length: int, action_repeat: int = 1, randomization_fn=None):
    """Brax's training wrappers (vmap, episode) around ``env``, with an auto-reset to fresh starts."""
    from brax.envs.wrappers import training as brax_training

    if randomization_fn is not None:
        raise ValueError("the environment draws its own starts; brax's randomization_fn is not supported")
    return FreshResetWrapper(brax_training.EpisodeWrapper(brax_training.VmapWrapper(env), episode_length,
                                                          action_repeat))


class FreshResetWrapper:
    """Brax's ``AutoResetWrapper`` with a fresh start for each finished episode: the wrapped (batched) environment's
    ``reset`` on keys split from each episode's ``info["rng"]``, computed only in the steps where some episode ends."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):  # observation_size, action_size, ... of the wrapped environment
        return getattr(self.__dict__["env"], name)

    @property
    def unwrapped(self):
        return self.env.unwrapped if hasattr(self.env, "unwrapped") else self.env

    def reset(self, rng):
        return self.env.reset(rng)

    def step(self, state, action):
        if "steps" in state.info:
            state.info.update(steps=jnp.where(state.done > 0, jnp.zeros_like(state.info["steps"]),
                                              state.info["steps"]))
        state = self.env.step(state.replace(done=jnp.zeros_like(state.done)), action)
        keys = jax.vmap(lambda k: jax.random.split(jax.random.wrap_key_data(k)))(state.info["rng"])
        next_rng, reset_keys = jax.random.key_data(keys[:, 0]), jax.random.key_data(keys[:, 1])
        done = state.done > 0

        def fresh(_):
            new = self.env.reset(reset_keys)
            return new.pipeline_state, new.obs

        pipeline_state, obs = jax.lax.cond(jnp.any(done), fresh, lambda _: (state.pipeline_state, state.obs), None)

        def where_done(new, old):
            return jnp.where(jnp.reshape(done, done.shape + (1,) * (new.ndim - done.ndim)), new, old)

        state.info["rng"] = jnp.where(done[:, None], next_rng, state.info["rng"])
        return state.replace(pipeline_state=jax.tree.map(where_done, pipeline_state, state.pipeline_state),
                             obs=where_done(obs, state.obs))


def train_ppo(env, num_timesteps: int, **kwargs):
    """``brax.training.agents.ppo.train`` on ``env`` (a :class:`mjx_ballcup.stepenv.Env`): episodes of its length,
    fresh starts (:func:`wrap_for_training`), one JAX device (the C physics steps the whole batch on all cores
    itself; ``max_devices_per_host`` may say otherwise). Returns brax's ``(make_policy, params, metrics)``."""
    return _train("ppo", env, num_timesteps, kwargs)


def train_sac(env, num_timesteps: int, **kwargs):
    """``brax.training.agents.sac.train`` on ``env``, as :func:`train_ppo` runs PPO."""
    return _train("sac", env, num_timesteps, kwargs)


def _train(agent: str, env, num_timesteps: int, kwargs: dict):
    install_jax_compat()
    import importlib

    trainer = importlib.import_module(f"brax.training.agents.{agent}.train")
    kwargs.setdefault("episode_length", env.episode_length)
    kwargs.setdefault("max_devices_per_host", 1)
    return trainer.train(environment=env, num_timesteps=num_timesteps, wrap_env_fn=wrap_for_training, **kwargs)


class StepPolicy(NamedTuple):
    """A policy acting step by step on the environment's observation: ``init(key) -> state``, ``act(state, obs, key) ->
    (state, action)`` (one instance; a stateless network keeps ``()``)."""

    init: Callable[[jax.Array], Any]
    act: Callable[[Any, jax.Array, jax.Array], tuple[Any, jax.Array]]


def brax_policy(make_policy, params, deterministic: bool = True) -> StepPolicy:
    """The policy brax's trainers return (``make_policy(params, deterministic)``: ``(obs, key) -> (action, extras)``,
    batched) as a :class:`StepPolicy`."""
    fn = make_policy(params, deterministic=deterministic)
    return StepPolicy(init=lambda key: (), act=lambda s, obs, key: (s, fn(obs[None], key)[0][0]))


def episodes(env, policy: StepPolicy, keys: jax.Array):
    """``policy`` on ``env`` for one episode from each start ``keys`` draws (vmapped, one compiled program): the task's
    success, return and divergence per start, from the environment's metrics summed over each episode."""

    def one(key):
        s = env.reset(key)  # the start the key draws: the evaluator's starts, start for start
        k_policy = jax.random.fold_in(key, _POLICY_TAG)

        def body(c, k):
            s, ps, live, sums = c
            ps, a = policy.act(ps, s.obs, jax.random.fold_in(k_policy, k))
            s = env.step(s, a)
            sums = {name: sums[name] + live * s.metrics[name] for name in sums}
            return (s, ps, live * (1.0 - s.done), sums), None

        sums = {name: jnp.float32(0.0) for name in ("success", "return", "diverged")}
        (s, _, _, sums), _ = jax.lax.scan(body, (s, policy.init(k_policy), jnp.float32(1.0), sums),
                                          jnp.arange(env.episode_length))
        return sums

    return jax.jit(jax.vmap(one))(keys)


def success_rows(cfg, policy: StepPolicy, noise_scales, num: int, seed: int, name: str = "policy", log=print,
                 **env_settings) -> list[dict]:
    """Success with 95 % Wilson intervals of a step policy at each noise level on the ``num`` held-out starts of
    ``seed``: the starts :func:`mjx_ballcup.evaluation.success_rows` runs a coupling on, row for row in its format."""
    from mjx_ballcup import evaluation, stats, stepenv

    keys = evaluation.start_keys(num, seed)
    rows = []
    for scale in noise_scales:
        env = stepenv.make_env(cfg, **(env_settings | dict(noise_scale=float(scale))))
        out = jax.device_get(episodes(env, policy, keys))
        k = int(np.sum(out["success"] > 0))
        lo, hi = stats.wilson_interval(k, num)
        rows.append(dict(coupling=name, noise_scale=float(scale), n=num, successes=k, success_rate=k / num,
                         ci95=[lo, hi], mean_return=float(np.mean(out["return"])),
                         diverged=int(np.sum(out["diverged"] > 0))))
        if log:
            log(f"  {name:8s} noise x{scale:g}: success {100 * k / num:5.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] "
                f"of {num}")
    return rows
