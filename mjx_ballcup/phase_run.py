"""One learning phase as a compiled program stepped one iteration at a time, and that phase in a run folder of its own.

:func:`run_phase` runs phase (a) or (b) of a config into ``out/phase_NAME`` (all seeds, and a sweep's values, as one
vmapped program); :func:`run_in_folder` runs it in a folder of its own (a rerun of a finished folder reads it back);
:func:`sweep_in_folder` cuts a sweep's result per value; :func:`extend_in_folder` continues a folder's phase (b) to
more iterations; :func:`load_phase_result` reads a finished phase back.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import build, coupling, distributed, policyfile, provenance, runfolder, strategies, train
from mjx_ballcup import config as config_lib
from mjx_ballcup import env as env_lib
from mjx_ballcup import physics as physics_lib
from mjx_ballcup import rollout as rollout_lib

_PROGRAMS: dict = {}  # compiled phase steps of this process, see run_phase



def digest(tree) -> str:
    """A sha256 of a pytree's arrays (shapes, dtypes, bytes): equal numbers, equal digest."""
    import hashlib

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        a = np.asarray(leaf)
        h.update(str((a.shape, a.dtype)).encode())
        h.update(a.tobytes())
    return h.hexdigest()



class PhaseResult(NamedTuple):
    params: coupling.PolicyParams  # the (first) seed's final policy
    all_params: list  # every seed's PolicyParams
    info: dict  # trials, wall-clock, success summary (JSON-able)
    metrics: dict  # metric name -> (iterations,) or (iterations, seeds)



def check_sweep(phases) -> None:
    """A sweep's phases differ only in their strategy's traced numbers (one program serves them all), else
    ValueError naming the first field that differs."""
    def structure(ph):
        return dataclasses.replace(ph, strategy=None), strategies.program_key(ph.strategy)

    ref = structure(phases[0])
    for ph in phases[1:]:
        got = structure(ph)
        if got != ref:
            diff = [f.name for f in dataclasses.fields(ph) if f.name != "strategy"
                    and getattr(ph, f.name) != getattr(phases[0], f.name)] or ["strategy (a field that is not traced, "
                                                                               "or which groups are searched)"]
            raise ValueError(f"a sweep's phases must differ only in their strategy's traced numbers; {diff[0]} "
                             "differs")



def run_phase(name: str, out: str, cfg: config_lib.Config, phase: config_lib.PhaseConfig, env, coupled, weights,
              primitive, *, checkpoint_every: int = 10, resume: bool = False, log=print, key_tag: int | None = None,
              host_sharding: bool = True, sweep=None) -> PhaseResult:
    """One learning phase into ``out/phase_NAME``: PoWER (or the configured strategy) over ``weights``.

    With ``cfg.seeds`` > 1 the seeds run as one vmapped program (split over the host devices), stepped one
    compiled iteration at a time (checkpoints, progress); with one seed the batch of rollouts is split instead.
    ``sweep`` (PhaseConfigs differing from ``phase`` only in their strategy's traced numbers, ``phase`` first):
    every value x every seed as runs of the one vmapped program, the hyper-parameters batched with the states;
    run r is value r // cfg.seeds with seed cfg.seed + r % cfg.seeds (the same keys for every value); the
    result's all_params, metrics and per-run info are in that order (:func:`split_sweep` cuts them per value).
    """
    folder = os.path.join(out, f"phase_{name}")
    os.makedirs(folder, exist_ok=True)
    ndev = len(jax.devices())
    nseeds = cfg.seeds
    values = list(sweep) if sweep else [phase]
    if sweep:
        if values[0] != phase:
            raise ValueError("a sweep's first phase must be the phase run")
        check_sweep(values)
    runs = len(values) * nseeds
    host_sharding = host_sharding and physics_lib.shardable(cfg.task.backend)
    # the compiled step closes over the primitive's numbers: one per (structure, numbers), reused in this process
    # (the strategy's traced numbers, e.g. a learning rate of a sweep, are arguments: they share the program)
    program_key = (env, coupled, cfg.rollout, cfg.task.backend, cfg.task.alpha, cfg.task.perceived,
                   cfg.task.uncertain, dataclasses.replace(phase, iterations=1, strategy=None),
                   strategies.program_key(phase.strategy), nseeds, ndev, host_sharding, digest((weights, primitive)),
                   len(values) if sweep and runs > 1 else None)
    cached = _PROGRAMS.get(program_key)
    if cached is None:
        problem, theta0, unravel = build.make_problem(env, coupled, primitive, weights, cfg.rollout, cfg.task.backend,
                                                      perceived=cfg.task.perceived, uncertain=cfg.task.uncertain,
                                                      noise_low=build.noise_low(phase))
        strategy = build.make_strategy(phase, problem, theta0.size)
    else:
        problem, theta0, unravel, strategy, step = cached
    sz = build.sizes(phase)
    hps = [build.hyper_params(build.make_strategy(v, problem, theta0.size), v, cfg.task.alpha,  # the numbers
                              cfg.perception_params(), cfg.model_params())
           for v in values]
    batched = bool(sweep) and runs > 1  # the hyper-parameters carry the runs' axis
    hp = jax.tree.map(lambda *a: jnp.stack([x for x in a for _ in range(nseeds)]), *hps) if batched else hps[0]
    hp_axis = 0 if batched else None
    if runs == 1:
        sharding = rollout_lib.sharding_for(sz.batch_size) if host_sharding else None
        iteration = train.make_iteration(problem, sz, strategy, sharding=sharding)
        state = train.init_learner(strategy, theta0, build.phase_key(cfg.seed, name, key_tag), hp.strategy)
        if sharding is not None:  # the learner state is replicated over the devices the rollouts use
            rep = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
            state, hp = distributed.put((state, hp), rep)
            place = lambda st: distributed.put(st, rep)
        else:
            place = None
        step_fn = iteration
    else:
        iteration = train.make_iteration(problem, sz, strategy, sharding=None)
        keys = jnp.stack([build.phase_key(cfg.seed + i % nseeds, name, key_tag) for i in range(runs)])
        state = jax.vmap(lambda k, h: train.init_learner(strategy, theta0, k, h), in_axes=(0, hp_axis))(
            keys, hp.strategy)
        step_fn = jax.vmap(iteration, in_axes=(0, hp_axis))
        seed_sh = rollout_lib.batch_sharding(ndev) if host_sharding and ndev > 1 and runs % ndev == 0 else None
        if seed_sh is not None:
            spec, rep = jax.sharding.PartitionSpec("batch"), jax.sharding.PartitionSpec()
            step_fn = jax.shard_map(step_fn, mesh=seed_sh.mesh, in_specs=(spec, spec if batched else rep),
                                    out_specs=spec, check_vma=False)
            state = distributed.put(state, seed_sh)
            if batched:
                hp = distributed.put(hp, seed_sh)
            place = lambda st: distributed.put(st, seed_sh)
        else:
            place = None
    log(f"phase ({name}): {strategy.name}, {theta0.size} parameters, {sz.rollouts_per_iteration} rollouts per "
        f"iteration (+{sz.batch_size - sz.rollouts_per_iteration} for the mean policy), {phase.iterations} "
        f"iterations, {nseeds} seed(s)"
        f"{f' x {len(values)} hyper-parameter value' + 's' * (len(values) > 1) if sweep else ''}, noise "
        f"{env_lib.describe_noise(phase.noise_scale)}; compiling ...")
    t0 = time.perf_counter()
    if cached is None:
        step = jax.jit(step_fn).lower(state, hp).compile()
        _PROGRAMS[program_key] = (problem, theta0, unravel, strategy, step)
    compile_s = time.perf_counter() - t0
    log(f"compiled in {compile_s:.1f} s" if cached is None else "compiled earlier in this process, reused")
    writer = runfolder.MetricsWriter(os.path.join(folder, "metrics.csv"), sz.rollouts_per_iteration, runs)
    hist = None
    if resume:
        try:
            _, _, hist = train.load_checkpoint(os.path.join(folder, "checkpoints"), state, log=None)
        except train.NoIntactCheckpoint as exc:  # every checkpoint damaged: start again (the same numbers)
            log(f"warning: {exc}; phase ({name}) starts again from iteration 0")
        except train.NoCheckpoint:  # stopped before its first checkpoint: the phase starts again, same numbers
            log(f"phase ({name}): no checkpoint was written yet; it starts from iteration 0")
    if hist is not None:
        writer.rewrite(hist)
    else:
        resume = False
        if os.path.exists(writer.path):
            os.remove(writer.path)

    def on_iteration(it, row):
        writer.append(it, row)
        runfolder.set_status(out, "running", phase=name, iteration=it + 1, iterations=phase.iterations)

    t0 = time.perf_counter()
    state, metrics = train.run_loop(step, state, hp, phase.iterations, rollouts_per_iteration=sz.rollouts_per_iteration
                                    * runs, checkpoint_dir=os.path.join(folder, "checkpoints"),
                                    checkpoint_every=checkpoint_every, resume=resume, log=log,
                                    on_iteration=on_iteration, place=place)
    wall = time.perf_counter() - t0
    means = np.asarray(distributed.to_host(jax.vmap(strategy.mean)(state.strategy) if runs > 1
                                           else strategy.mean(state.strategy)))
    means = means.reshape(runs, -1)
    all_params = [coupling.PolicyParams(unravel(jnp.asarray(m)), primitive) for m in means]
    for i, p in enumerate(all_params):
        policyfile.save_policy(policy_path(folder, i, cfg.seed, nseeds if sweep else None), coupled, p,
                    dict(phase=name, iterations=phase.iterations, seed=cfg.seed + i % nseeds, strategy=strategy.name)
                    | (dict(value_index=i // nseeds) if sweep else {}))
    succ = np.asarray(metrics["mean_policy_success"]).reshape(len(metrics["mean_policy_success"]), -1)  # (it, seeds)
    firsts = [int(np.argmax(col >= 1.0)) + 1 if np.any(col >= 1.0) else None for col in succ.T]
    per = sz.rollouts_per_iteration
    info = dict(iterations=phase.iterations, rollouts_per_iteration=per, trials=phase.iterations * per,
                compile_s=compile_s, wall_s=wall, seeds=nseeds,
                first_iteration_mean_policy_all_success=firsts[0] if runs == 1 else firsts,
                trials_to_first_all_success=(None if firsts[0] is None else firsts[0] * per) if runs == 1 else
                [None if f is None else f * per for f in firsts],
                final_mean_policy_success=(float(succ[-1, 0]) if runs == 1 else succ[-1].tolist()) if len(succ)
                else None)
    if sweep:
        info["sweep_values"] = len(values)
    return PhaseResult(all_params[0], all_params, info, metrics)



def chunk_for(batch: int, seeds: int, per_device: int = 256) -> int:
    """A chunk size with which runs per device x chunk stays within one device's good vmap size (map_batch)."""
    ndev = len(jax.devices())
    runs = seeds // ndev if seeds % ndev == 0 else seeds
    return max(1, min(batch, per_device // max(1, runs)))



def is_finished_folder(folder: str, cfg: config_lib.Config) -> bool:
    """Whether ``folder`` holds a finished run of ``cfg`` (its config.json read with today's defaults: a field added
    since the run, at its default, is the same program)."""
    status = runfolder.read_json(os.path.join(folder, "status.json"), {}) or {}
    return status.get("state") == "finished" and _same_config(folder, cfg)


def _same_config(folder: str, cfg: config_lib.Config) -> bool:
    try:
        return config_lib.load(os.path.join(folder, "config.json")) == cfg
    except (OSError, config_lib.ConfigError):
        return False



def run_in_folder(folder: str, cfg: config_lib.Config, phase_name: str, env, coupled, weights, primitive, *,
                  log=print, sweep=None, checkpoint_every: int = 0, **extra) -> PhaseResult:
    """One learning phase of ``cfg`` (all its seeds as one program) in a run folder of its own, or, when the folder
    holds a finished run of the same config, its result read back (a rerun skips finished programs). ``sweep``:
    the phase configs of a hyper-parameter sweep (:func:`run_phase`; config.json holds the first value's,
    sweep.json every value's), its runs in run_phase's order. With ``checkpoint_every`` > 0 the program checkpoints,
    and a rerun of the same config after a kill continues from the folder's last checkpoint (the same numbers as
    an uninterrupted run)."""
    phases = list(sweep) if sweep else None
    if phases:
        cfg = dataclasses.replace(cfg, **{f"phase_{phase_name}": phases[0]})
        want = json.loads(json.dumps([dataclasses.asdict(ph) for ph in phases]))
    sweep_path = os.path.join(folder, "sweep.json")
    same_sweep = not phases or (runfolder.read_json(sweep_path, {}) or {}).get("phases") == want
    if is_finished_folder(folder, cfg) and same_sweep:
        log(f"finished earlier, skipped (delete {folder} to run it again)")
        return load_phase_result(folder, phase_name, len(phases or [0]) * cfg.seeds, cfg.seed,
                                 sweep_seeds=cfg.seeds if phases else None)
    resume = (checkpoint_every > 0 and same_sweep and _same_config(folder, cfg)
              and os.path.isdir(os.path.join(folder, f"phase_{phase_name}", "checkpoints")))
    if resume:
        log(f"{folder}: the same program stopped before it finished; it continues from its last checkpoint")
    with runfolder.folder_lock(folder):
        config_lib.save(cfg, os.path.join(folder, "config.json"))
        if phases:
            runfolder.write_json(sweep_path, dict(phases=want, runs="value-major: run r is value r // seeds, seed "
                                                  "seed + r % seeds (metrics.csv's seed column is r)"))
        provenance.write_meta(folder, **extra)
        runfolder.set_status(folder, "running")
        res = run_phase(phase_name, folder, cfg, getattr(cfg, f"phase_{phase_name}"), env, coupled, weights,
                        primitive, checkpoint_every=checkpoint_every, resume=resume, log=log, sweep=phases)
        runfolder.set_status(folder, "finished", info={phase_name: res.info})
    return res


def take_runs(res: PhaseResult, runs) -> PhaseResult:
    """The runs ``runs`` (indices) of a program's result as a program of ``len(runs)`` seeds would return it
    (metrics (iterations, seeds), or (iterations,) with one seed; per-run info lists likewise)."""
    runs, total = [int(r) for r in runs], len(res.all_params)
    pick = (lambda x: [x[r] for r in runs]) if len(runs) > 1 else (lambda x: x[runs[0]])
    metrics = {}
    for k, a in res.metrics.items():
        a2 = np.asarray(a).reshape(len(a), -1)
        # one number per iteration for all runs (wall_s) stays as it is
        metrics[k] = np.asarray(a) if a2.shape[1] != total else a2[:, runs] if len(runs) > 1 else a2[:, runs[0]]
    info = {k: pick(x) if isinstance(x, list) and len(x) == total else x for k, x in res.info.items()}
    params = [res.all_params[r] for r in runs]
    return PhaseResult(params[0], params, info, metrics)


def split_sweep(res: PhaseResult, values: int, seeds: int) -> list[PhaseResult]:
    """A sweep's result (:func:`run_phase` with ``sweep``) cut per value: each as a program of ``seeds`` seeds
    would return it (:func:`take_runs`)."""
    return [take_runs(res, range(v * seeds, (v + 1) * seeds)) for v in range(values)]



def sweep_in_folder(folder: str, cfg: config_lib.Config, phase_name: str, phases, env, coupled, weights, primitive, *,
                    log=print, **extra) -> list[PhaseResult]:
    """A hyper-parameter sweep: phase ``phase_name`` of ``cfg`` at each of ``phases`` (the phase configs of the
    values, differing only in traced numbers) x ``cfg.seeds`` seeds, ONE vmapped program in one run folder
    (:func:`run_in_folder` with ``sweep``); one PhaseResult per value."""
    phases = list(phases)
    res = run_in_folder(folder, cfg, phase_name, env, coupled, weights, primitive, log=log, sweep=phases, **extra)
    return split_sweep(res, len(phases), cfg.seeds)



def extend_in_folder(folder: str, cfg: config_lib.Config, env, coupled, weights, primitive, *, checkpoint_every: int,
                   log=print, **extra) -> PhaseResult:
    """Phase (b) of ``cfg`` in its run folder, continued from the folder's last checkpoint when it has one: one run
    extended on resume to each of a rising sequence of ``cfg.phase_b.iterations`` (learning curves evaluated at
    points; with ``checkpoint_every`` the last point, the numbers are those of one run to the last point)."""
    n_it = cfg.phase_b.iterations
    with runfolder.folder_lock(folder):
        config_lib.save(cfg, os.path.join(folder, "config.json"))
        provenance.write_meta(folder, **extra)
        runfolder.set_status(folder, "running", iterations=n_it)
        res = run_phase("b", folder, cfg, cfg.phase_b, env, coupled, weights, primitive,
                        checkpoint_every=checkpoint_every,
                        resume=os.path.isdir(os.path.join(folder, "phase_b", "checkpoints")), log=log)
        runfolder.set_status(folder, "finished", iterations=n_it, info={"b": res.info})
    return res



def policy_path(folder: str, index: int, seed: int, sweep_seeds: int | None = None) -> str:
    """The policy file of a phase folder's ``index``-th run of a program whose first seed is ``seed``: the seed's,
    or with ``sweep_seeds`` (a sweep of that many seeds per value) value index // sweep_seeds's."""
    if sweep_seeds:
        return os.path.join(folder, f"policy_value{index // sweep_seeds}_seed{seed + index % sweep_seeds}.npz")
    return os.path.join(folder, "policy.npz" if index == 0 else f"policy_seed{seed + index}.npz")



def load_phase_result(out: str, name: str, seeds: int, seed: int = 0, sweep_seeds: int | None = None) -> PhaseResult:
    """A finished phase read back from its run folder (policies, metrics.csv, the info in status.json); ``seeds``:
    its runs (a sweep's: values x ``sweep_seeds``)."""
    folder = os.path.join(out, f"phase_{name}")
    all_params = [policyfile.load_policy(policy_path(folder, i, seed, sweep_seeds))[1] for i in range(seeds)]
    with open(os.path.join(folder, "metrics.csv")) as f:
        rows = list(csv.DictReader(f))
    keys = [k for k in rows[0] if k not in ("iteration", "trials", "seed")]
    its = sorted({int(r["iteration"]) for r in rows})
    metrics = {}
    for k in keys:
        a = np.zeros((len(its), seeds))
        for r in rows:
            a[int(r["iteration"]) - 1, int(r["seed"]) if seeds > 1 else 0] = float(r[k])  # the seed's index
        metrics[k] = a if seeds > 1 else a[:, 0]
    info = (runfolder.read_json(os.path.join(out, "status.json"), {}) or {}).get("info", {}).get(name, {})
    return PhaseResult(all_params[0], all_params, info, metrics)

