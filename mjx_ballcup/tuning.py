"""The tuned PD baseline: the interpretable PD coupling (:func:`mjx_ballcup.coupling.hand_tuned`) with its gains
searched on training starts, so that the learned coupling is compared with a baseline tuned as seriously.

Searched: the position gain of the horizontal axes (kp_x, kp_y) and of the vertical axis (kp_z), the velocity
gains (kd_x, kd_y, kd_z) and the onset t_on, seven numbers ``theta`` (:class:`PDGains`). The search is the
cross-entropy method of :mod:`mjx_ballcup.strategies.cem` behind the package's Strategy interface. Every
candidate of an iteration runs on the same perturbed starts (common random numbers: candidates differ by their
gains, not by their luck), fresh starts each iteration; the fitness is the success rate on those starts plus
``return_weight`` x the mean return (at the training noise most gains succeed or fail alike; the return orders
them within a success count). All candidates x starts of an iteration are one vmapped, jitted program.

The starts come from a training seed; held-out evaluation uses other seeds.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import coupling, physics
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib
from mjx_ballcup.strategies import cem
from mjx_ballcup.types import Evaluation


class PDGains(NamedTuple):
    kp: jax.Array  # (3,) m/s^2 per m, axes x, y, z
    kd: jax.Array  # (3,) m/s^2 per m/s
    t_on: jax.Array  # () s, onset


GROUP = np.array([0, 0, 1, 2, 2, 2, 3])  # theta's groups: kp_xy, kp_z, kd, t_on (each with its own search std)
DEFAULT_SIGMA = (80.0, 40.0, 3.0, 0.15)  # the search's initial std per group
DEFAULT_START = (150.0, 150.0, 0.0, 2.0, 2.0, 0.0, 0.1)  # theta the search starts from


def from_vector(theta) -> PDGains:
    """theta (7,) -> gains; horizontal position gains, velocity gains and onset are kept >= 0."""
    theta = jnp.asarray(theta, jnp.float32)
    kp = jnp.concatenate([jnp.maximum(theta[:2], 0.0), theta[2:3]])
    return PDGains(kp=kp, kd=jnp.maximum(theta[3:6], 0.0), t_on=jnp.maximum(theta[6], 0.0))


def as_dict(gains: PDGains) -> dict:
    return dict(kp=[float(v) for v in np.asarray(gains.kp)], kd=[float(v) for v in np.asarray(gains.kd)],
                t_on=float(gains.t_on))


def from_dict(d: dict) -> PDGains:
    return PDGains(kp=jnp.asarray(d["kp"], jnp.float32), kd=jnp.asarray(d["kd"], jnp.float32),
                   t_on=jnp.float32(d["t_on"]))


def pd_weights(coupled, primitive, w, gains: PDGains) -> coupling.CoupledWeights:
    return coupling.hand_tuned(coupled, primitive, w, kp=gains.kp, kd=gains.kd, t_on=gains.t_on)


@functools.lru_cache(maxsize=4)
def make_candidate_evaluator(env, coupled, rollout_cfg=rollout_lib.RolloutConfig(), sharding=None,
                             chunk_size: int = 256, backend: str = physics.DEFAULT):
    """jitted (PolicyParams (the base w), thetas (C, 7), starts data (P,)) -> TaskSignals (C, P)."""
    from mjx_ballcup import build

    ro = build.policy_rollout(env, coupled, rollout_cfg, backend)
    if not physics.shardable(backend):
        sharding = None  # the C backend runs on one JAX device (mjx_ballcup.physics.shardable)

    @jax.jit
    def evaluate(params, thetas, data):
        c, p = thetas.shape[0], jax.tree.leaves(data)[0].shape[0]
        weights = jax.vmap(lambda th: pd_weights(coupled, params.primitive, params.weights.w, from_vector(th)))(thetas)
        rep = lambda x: jnp.repeat(x, p, axis=0)  # noqa: E731  candidate-major
        tile = lambda x: jnp.tile(x, (c,) + (1,) * (x.ndim - 1))  # noqa: E731
        flat_w = jax.tree.map(rep, weights)
        flat_d = jax.tree.map(tile, data)

        def single(w_, d):
            traj, _ = ro(coupling.PolicyParams(w_, params.primitive), d)
            return env_lib.signals(env, traj, env_lib.ALPHA)

        sig = rollout_lib.map_batch(single, flat_w, flat_d, sharding=sharding, chunk_size=chunk_size)
        return jax.tree.map(lambda x: x.reshape((c, p) + x.shape[1:]), sig)

    return evaluate


class SearchResult(NamedTuple):
    gains: PDGains  # the search's final mean
    history: list  # per iteration: mean theta, elite fitness, best fitness, seconds


def search(env, coupled, params: coupling.PolicyParams, *, noise_scale: float, seed: int, iterations: int = 8,
           candidates: int = 24, starts: int = 96, elite_fraction: float = 0.25, return_weight: float = 100.0,
           start=DEFAULT_START, sigma=DEFAULT_SIGMA, log=print, backend: str = physics.DEFAULT) -> SearchResult:
    """CEM over the PD coupling's seven gains on training starts of ``seed`` at ``noise_scale`` x the paper's stds.

    ``params`` gives the primitive and its w (the coupling is replaced). Returns the final mean's gains.
    """
    n = candidates * starts
    sharding = rollout_lib.sharding_for(n) if physics.shardable(backend) else None
    ev = make_candidate_evaluator(env, coupled, rollout_lib.RolloutConfig(control_dt=coupled.control_dt), sharding,
                                  backend=physics.resolve(backend))
    strat = cem.make(cem.Config(sigma=tuple(sigma), elite_fraction=elite_fraction, smoothing=0.7, std_add=0.05),
                     7, candidates, group=GROUP)
    hp = strat.default_params()
    key = jax.random.key(seed)
    state = strat.init(key, jnp.asarray(start, jnp.float32), hp)
    task = env_lib.noise(noise_scale)
    history = []
    for it in range(iterations):
        t0 = time.perf_counter()
        key, k_ask, k_start = jax.random.split(key, 3)
        thetas, state = strat.ask(k_ask, state, hp)
        data = jax.vmap(lambda k: env_lib.reset(k, env, task))(jax.random.split(k_start, starts))
        sig = jax.device_get(ev(*jax.device_get((params, thetas, data))))  # host arrays: placed by the program
        fitness = np.mean(sig.success, axis=1) + return_weight * np.mean(sig.ret, axis=1)
        state, metrics = strat.tell(state, thetas, Evaluation(log_ret=jnp.asarray(fitness, jnp.float32),
                                                              log_rewards=None), hp)
        mean = from_vector(state.mean)
        row = dict(iteration=it + 1, gains=as_dict(mean), elite_fitness=float(metrics.elite_fitness),
                   best_success=float(np.max(np.mean(sig.success, axis=1))),
                   mean_success=float(np.mean(sig.success)), seconds=time.perf_counter() - t0)
        history.append(row)
        if log:
            g = row["gains"]
            log(f"  pd search {it + 1}/{iterations}: kp {g['kp'][0]:.0f} {g['kp'][1]:.0f} {g['kp'][2]:.0f}  "
                f"kd {g['kd'][0]:.1f} {g['kd'][1]:.1f} {g['kd'][2]:.1f}  t_on {g['t_on']:.2f}  best candidate "
                f"{100 * row['best_success']:.0f} %, all {100 * row['mean_success']:.0f} %  ({row['seconds']:.0f} s)")
    return SearchResult(gains=from_vector(state.mean), history=history)


def search_into(out: str, policy: str, *, noise_scale: float, seed: int, iterations: int, candidates: int,
                starts: int, backend: str = physics.DEFAULT, log=print, command=None) -> dict:
    """:func:`search` on the w and primitive of ``policy`` (a file or a shipped name), its record written to
    ``out/pd_search.json`` (gains, history, settings, seconds, the policy's name; provenance in ``out/meta.json``);
    a rerun with the same settings returns the record without searching, one with other settings is refused."""
    import os

    from mjx_ballcup import policyfile, provenance, runfolder

    settings = dict(noise_scale=float(noise_scale), seed=int(seed), iterations=int(iterations),
                    candidates=int(candidates), starts=int(starts), base_policy=policy,
                    physics=physics.resolve(backend))
    path = os.path.join(out, "pd_search.json")
    held = runfolder.read_json(path, None)
    if held is not None:
        if {k: held.get(k) for k in settings} != settings:
            raise ValueError(f"{path} holds a search with {({k: held.get(k) for k in settings})}, not {settings}: "
                             "name another folder")
        return held
    os.makedirs(out, exist_ok=True)
    provenance.record_invocation(out, ["pd"], physics=settings["physics"], command=command)
    coupled, params, _ = policyfile.load_policy(policyfile.resolve(policy))
    t0 = time.perf_counter()
    res = search(env_lib.load(), coupled, params, noise_scale=noise_scale, seed=seed, iterations=iterations,
                 candidates=candidates, starts=starts, log=log, backend=settings["physics"])
    rec = settings | dict(gains=as_dict(res.gains), history=res.history, seconds=time.perf_counter() - t0)
    runfolder.write_json(path, rec)
    return rec
