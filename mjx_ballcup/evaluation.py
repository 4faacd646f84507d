"""Success of a policy on held-out perturbed starts: the compiled evaluator (one per structure, the policy's numbers
are arguments), rows of success with 95 % Wilson intervals per coupling and noise level, and :func:`evaluate`, the
front door (``mb.evaluate``).
"""

from __future__ import annotations

import functools
import os

import jax
import numpy as np

from mjx_ballcup import build, coupling, distributed, policyfile, seeds, stats
from mjx_ballcup import env as env_lib
from mjx_ballcup import physics as physics_lib
from mjx_ballcup import rollout as rollout_lib


def make_evaluator(env, coupled, rollout_cfg: rollout_lib.RolloutConfig = rollout_lib.RolloutConfig(),
                   sharding=None, chunk_size: int = 256, backend: str = physics_lib.DEFAULT, perceived: bool = False,
                   uncertain: bool = False):
    """jitted (PolicyParams, keys (B,), TaskParams) -> TaskSignals (B,), the policy shared by the batch (one per
    structure: the policy's numbers are arguments, so every policy of that structure reuses it, however the
    arguments were spelled: positional or keyword). A backend that cannot be sharded runs on one device.
    ``perceived``: the ball seen through the camera and tracker of the TaskParams' ``perception`` numbers;
    ``uncertain``: each rollout on a model drawn with its ``model`` stds."""
    backend = physics_lib.resolve(backend)
    if not physics_lib.shardable(backend):
        sharding = None
    return _evaluator(env, coupled, rollout_cfg, sharding, chunk_size, backend, bool(perceived), bool(uncertain))



@functools.lru_cache(maxsize=16)
def _evaluator(env, coupled, rollout_cfg, sharding, chunk_size, backend, perceived, uncertain):
    ro = build.policy_rollout(env, coupled, rollout_cfg, backend, perceived=perceived, uncertain=uncertain)

    @jax.jit
    def evaluate(params, keys, task):
        data = jax.vmap(lambda k: build.start(env, k, task, perceived, uncertain))(keys)

        def single(p, alpha, d):
            traj, _ = ro(p, d)
            return env_lib.signals(env, traj, alpha)

        return rollout_lib.map_batch(single, data, shared=(params, task.alpha), sharding=sharding,
                                     chunk_size=chunk_size)

    return evaluate



def start_keys(num: int, seed: int, padded: bool = False):
    """The keys of the ``num`` held-out starts of ``seed`` (``padded``: with extra keys to whole shards, the first
    ``num`` the same for every device count)."""
    ndev = len(jax.devices())
    keys = jax.random.split(jax.random.key(seed), num + (-num) % ndev)
    return keys if padded else keys[:num]


def success_rows(evaluate, params_by_coupling: dict, noise_scales, num: int, seed: int, alpha: float = env_lib.ALPHA,
                 log=print, perception=None, model=None) -> list[dict]:
    """Success with 95 % Wilson intervals for each coupling and noise level on ``num`` held-out starts of ``seed``
    (``perception``: the camera's numbers, for an evaluator made ``perceived``; ``model``: the uncertain model's
    stds, for one made ``uncertain``).

    The batch is padded to whole shards; the extra starts are dropped (the first ``num`` are the same starts for
    every device count)."""
    keys = start_keys(num, seed, padded=True)
    rows = []
    for which, params in params_by_coupling.items():
        for scale in noise_scales:
            args = distributed.replicate((params, keys, env_lib.noise(scale, alpha, perception, model)),
                                         rollout_lib.batch_sharding().mesh)
            sig = distributed.to_host(evaluate(*args))
            k = int(np.sum(sig.success[:num]))
            lo, hi = stats.wilson_interval(k, num)
            rows.append(dict(coupling=which, noise_scale=float(scale), n=num, successes=k, success_rate=k / num,
                             ci95=[lo, hi], mean_return=float(np.mean(sig.ret[:num])),
                             diverged=int(np.sum(sig.diverged[:num]))))
            if log:
                log(f"  {which:8s} noise {env_lib.describe_noise(scale):22s}: success {100 * k / num:5.1f} % "
                    f"[{100 * lo:.1f}, {100 * hi:.1f}] of {num}")
    return rows



def starts_at(level: float, num: int, perception=None, model=None) -> int:
    """How many starts a noise level is evaluated on: 1 at level 0 where the rollout is then deterministic (the
    nominal start, the simulator's ball, the nominal model), else ``num`` (a camera's or a model's draws differ per
    start even there)."""
    return 1 if level == 0 and perception is None and model is None else num


def success_by_level(env, coupled, rollout_cfg, params_list, levels, num: int, seed: int,
                     backend: str = physics_lib.DEFAULT, alpha: float = env_lib.ALPHA, perception=None,
                     model=None) -> list[dict]:
    """:func:`success_rows` of each policy (``policy``: its index) at each noise level on ``num`` held-out starts of
    ``seed``; level 0 is the nominal start, evaluated once (n = 1) where nothing else is drawn (:func:`starts_at`).
    ``perception``: the camera's numbers (None: the
    simulator's ball); ``model``: the uncertain model's stds (None: the nominal model)."""
    rows = []
    for level in levels:
        n = starts_at(level, num, perception, model)
        ev = make_evaluator(env, coupled, rollout_cfg, sharding=rollout_lib.sharding_for(n + (-n) % len(jax.devices())),
                            chunk_size=256, backend=backend, perceived=perception is not None,
                            uncertain=model is not None)
        for i, p in enumerate(params_list):
            rows += [r | dict(policy=i) for r in success_rows(ev, {"p": p}, (level,), n, seed, alpha, log=None,
                                                              perception=perception, model=model)]
    return rows



def evaluate(policy, *, noise_scales=(1.0, 2.0), num: int = 1000, seed: int = seeds.TEST_SEED,
             couplings=("learned",), gains: dict | None = None, horizon: int = 200, env=None, log=print,
             backend: str = physics_lib.DEFAULT, task=None) -> list[dict]:
    """Held-out success of a policy (a policy.npz path, or (CoupledConfig, PolicyParams)) per coupling and noise.

    ``gains`` are the PD coupling's (kp, kd, t_on) for the 'hand' rows (default: coupling.hand_tuned's);
    ``backend`` the physics (:data:`mjx_ballcup.physics.CHOICES`); ``task`` a
    :class:`mjx_ballcup.config.TaskConfig` (its model file, reward sharpness, perception and uncertain model; its
    backend is ``backend``'s)."""
    from mjx_ballcup import config as config_lib

    build.check_evaluation_fits(num)
    coupled, params = policyfile.load_policy(policy)[:2] if isinstance(policy, (str, os.PathLike)) else policy
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=horizon)
    cfg = config_lib.Config(task=task or config_lib.TaskConfig(), rollout=rcfg)  # checks the camera's rate
    env = env_lib.load(cfg.task.xml) if env is None else env
    ev = make_evaluator(env, coupled, rcfg, sharding=rollout_lib.sharding_for(num + (-num) % len(jax.devices())),
                        backend=backend, perceived=cfg.task.perceived, uncertain=cfg.task.uncertain)
    variants = {c: coupling.PolicyParams(build.coupling_variant(coupled, params.primitive, params.weights, c,
                                                          **(gains or {})), params.primitive) for c in couplings}
    return success_rows(ev, variants, noise_scales, num, seed, cfg.task.alpha, log=log,
                        perception=cfg.perception_params(), model=cfg.model_params())

