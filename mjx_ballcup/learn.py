"""The learning command's work: run phase (a) and/or (b) into a run folder, with checkpoints.

Layout of a run folder:
  config.json                 every setting (a resumed run must match it)
  phase_a/ metrics.csv, checkpoints/, policy.npz, nominal.npz (the successful nominal rollout)
  phase_b/ metrics.csv, checkpoints/, policy.npz
  summary.json                final success rates and trial counts
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import coupling, pipeline, train
from mjx_ballcup import rollout as rollout_lib


@dataclasses.dataclass(frozen=True)
class PhaseSettings:
    iterations: int
    samples: int
    conditions: int
    sigma_w: float
    sigma_kappa: float
    sigma_delta: float
    pos_std: float
    vel_std: float
    reuse_history: bool = True
    time_varying: bool = False
    adapt_variance: bool = False
    sigma_floor: float = 0.1


def write_metrics_csv(path, metrics: dict, rollouts_per_iteration: int):
    keys = list(metrics)
    n = len(metrics[keys[0]]) if keys else 0
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "trials"] + keys)
        for i in range(n):
            w.writerow([i + 1, (i + 1) * rollouts_per_iteration] + [float(metrics[k][i]) for k in keys])


def run_phase(name, out, env, coupled, weights, primitive, settings: PhaseSettings, *, horizon, seed,
              checkpoint_every, resume, sharding, log=print):
    folder = os.path.join(out, f"phase_{name}")
    os.makedirs(folder, exist_ok=True)
    lcfg = train.LearnConfig(num_samples=settings.samples, num_conditions=settings.conditions, horizon=horizon,
                             reuse_history=settings.reuse_history, time_varying=settings.time_varying,
                             adapt_variance=settings.adapt_variance)
    problem, theta0 = train.make_problem(env, coupled, primitive, weights, lcfg)
    iteration, pcfg = train.make_iteration(problem, lcfg, sharding=sharding)
    hp = train.hyper_params(settings.sigma_w, settings.sigma_kappa, settings.sigma_delta, settings.pos_std,
                            settings.vel_std, sigma_floor=settings.sigma_floor)
    state = train.init_learner(pcfg, theta0, jax.random.fold_in(jax.random.key(seed), ord(name)))
    if sharding is not None:  # the learner state is replicated over the devices the rollouts use
        rep = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
        state, hp = jax.device_put((state, hp), rep)
    log(f"phase ({name}): {pcfg.num_dims} parameters, {lcfg.rollouts_per_iteration} rollouts per iteration "
        f"(+{settings.conditions} for the mean policy), {settings.iterations} iterations; compiling ...")
    t0 = time.perf_counter()
    step = jax.jit(iteration).lower(state, hp).compile()
    log(f"compiled in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    state, metrics = train.run_loop(step, state, hp, settings.iterations,
                                    rollouts_per_iteration=lcfg.rollouts_per_iteration,
                                    checkpoint_dir=os.path.join(folder, "checkpoints"),
                                    checkpoint_every=checkpoint_every, resume=resume, log=log)
    wall = time.perf_counter() - t0
    write_metrics_csv(os.path.join(folder, "metrics.csv"), metrics, lcfg.rollouts_per_iteration)
    learned = problem.unravel(jnp.asarray(np.asarray(state.power.mean)))  # off the devices of the mesh
    params = coupling.PolicyParams(learned, primitive)
    pipeline.save_policy(os.path.join(folder, "policy.npz"), coupled, params,
                         dict(phase=name, iterations=settings.iterations, seed=seed))
    succ = np.asarray(metrics["mean_policy_success"])
    first = int(np.argmax(succ >= 1.0)) + 1 if np.any(succ >= 1.0) else None
    return params, dict(iterations=settings.iterations, rollouts_per_iteration=lcfg.rollouts_per_iteration,
                        trials=settings.iterations * lcfg.rollouts_per_iteration, wall_s=wall,
                        first_iteration_mean_policy_all_success=first,
                        trials_to_first_all_success=None if first is None else first * lcfg.rollouts_per_iteration,
                        final_mean_policy_success=float(succ[-1]) if len(succ) else None)


@functools.lru_cache(maxsize=8)
def _single_rollout(env, coupled, horizon):
    """One jitted single rollout per (task, primitive structure, horizon): compiled once, reused."""
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=horizon)
    return jax.jit(rollout_lib.make_rollout(env, coupling.make_policy(coupled), rcfg))


def nominal_rollout(env, coupled, params, horizon, data0=None):
    """One rollout of ``params`` from the nominal start (or ``data0``); returns (Trajectory, TaskSignals)."""
    traj, _ = _single_rollout(env, coupled, horizon)(params, env.mjx_data0 if data0 is None else data0)
    return traj, rollout_lib.signals(env, traj)
