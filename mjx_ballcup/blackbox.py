"""The task as an objective another optimizer calls: flat parameters in, returns and successes out, jittable.

``obj = mb.objective(cfg)`` (phase "b": the perceptual coupling from where the main job starts it) gives
``obj.dim``, ``obj.initial`` (the phase's start as a flat vector), ``obj.scale`` (the configured strategy's
exploration std of each parameter's group; 0 where the phase keeps it frozen) and ``obj(thetas (B, dim), key) ->
(returns (B,), success (B,))``: one closed-loop rollout per row from a start drawn from ``key`` at the phase's
noise, on the configured physics; ``jax.jit(obj.evaluate)`` compiles it. An optimizer that searches in unit
coordinates evaluates ``initial + scale * z``:

    obj = mb.objective(mb.default_config())
    f = jax.jit(lambda z, key: obj(obj.initial + obj.scale * z, key))   # z (B, dim) -> (returns, success)

``obj.unravel(theta)`` is the policy's ``CoupledWeights``; ``obj.policy(theta)`` the ``PolicyParams`` that
``mb.evaluate`` and ``mb.save_policy`` take.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import build, coupling, policyfile, train
from mjx_ballcup import config as config_lib
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import env as env_lib
from mjx_ballcup import physics as physics_lib

PHASE_B_START = "reproduce_a_hand"  # the shipped phase (a) policy phase (b) starts from by default


class Objective(NamedTuple):
    dim: int
    initial: jax.Array  # (dim,) the phase's start
    scale: np.ndarray  # (dim,) the configured exploration std of each parameter (0: frozen in the phase)
    group: np.ndarray  # (dim,) parameter group: 0 w, 1 kappa, 2 delta
    evaluate: Callable  # (thetas (B, dim), key) -> (returns (B,), success (B,))
    unravel: Callable  # theta (dim,) -> coupling.CoupledWeights
    primitive: coupling.Primitive
    coupled: coupling.CoupledConfig

    def __call__(self, thetas, key):
        return self.evaluate(thetas, key)

    def policy(self, theta) -> coupling.PolicyParams:
        return coupling.PolicyParams(self.unravel(jnp.asarray(theta)), self.primitive)


def objective(cfg: config_lib.Config | None = None, phase: str = "b", *, start: str | None = None,
              noise_scale: float | None = None, log=None) -> Objective:
    """The learning problem of phase ``phase`` of ``cfg`` as an :class:`Objective` (module docstring).

    Phase "a" starts from the imitation of ``cfg.task.demonstration``; phase "b" from ``start`` (a policy file or a
    shipped policy's name; default the shipped phase (a) policy) with ybar refitted and ``cfg.primitive``'s coupling,
    as the main job's phase (b) starts. ``noise_scale`` replaces the phase's start noise (x the paper's stds)."""
    cfg = config_lib.default_config() if cfg is None else cfg
    if phase not in ("a", "b"):
        raise ValueError(f"phase must be 'a' or 'b', got {phase!r}")
    backend = physics_lib.resolve(cfg.task.backend)
    env = build.load_env(cfg)
    if phase == "a":
        coupled = build.coupled_config(cfg)
        weights, prim = build.imitate(coupled, demo_lib.load(cfg.task.demonstration))
    else:
        coupled, params, _ = policyfile.load_policy(start or PHASE_B_START)
        weights, prim = build.phase_b_start(env, cfg, coupled, params, log=log or (lambda s: None))
    ph = getattr(cfg, f"phase_{phase}")
    problem, theta0, unravel = build.make_problem(env, coupled, prim, weights, cfg.rollout, backend,
                                                  perceived=cfg.task.perceived, uncertain=cfg.task.uncertain,
                                                  noise_low=build.noise_low(ph) if noise_scale is None else 1.0)
    task = env_lib.noise(ph.noise_range[1] if noise_scale is None else noise_scale, cfg.task.alpha,
                         cfg.perception_params(), cfg.model_params())
    rollouts = train.evaluate_fn(problem)
    group = np.asarray(problem.group)
    sigma = np.broadcast_to(np.asarray(getattr(ph.strategy, "sigma", 1.0), np.float32), (3,))
    scale = sigma[group]

    def evaluate(thetas, key):
        thetas = jnp.asarray(thetas, jnp.float32)
        if thetas.ndim != 2 or thetas.shape[1] != theta0.size:
            raise ValueError(f"thetas must be (B, {theta0.size}), got {thetas.shape}")
        data = jax.vmap(lambda k: problem.reset(k, task))(jax.random.split(key, thetas.shape[0]))
        sig = rollouts(thetas, data, task)
        return sig.ret, sig.success

    return Objective(int(theta0.size), jnp.asarray(theta0), scale, group, evaluate, unravel, prim, coupled)
