"""The paper's pipeline, once (DESIGN §1): imitation -> phase (a) -> ybar -> phase (b) -> evaluation.

:func:`run` takes a :class:`mjx_ballcup.config.Config` and a run folder (its layout: :mod:`mjx_ballcup.runfolder`);
``mjx-ballcup learn`` calls it. ``--resume`` continues bit for bit, or extends the run when asked for more iterations.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import NamedTuple

import jax
import numpy as np

from mjx_ballcup import build, coupling, distributed, evaluation, phase_run, policyfile, provenance, runfolder
from mjx_ballcup import config as config_lib
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import physics as physics_lib
from mjx_ballcup import rollout as rollout_lib


class RunResult(NamedTuple):
    out: str
    config: config_lib.Config
    policy: str  # path of the final policy (phase b's, or phase a's when phase b is skipped)
    summary: dict



def _check_folder(out: str, cfg: config_lib.Config, resume: bool, phases: str = "both") -> None:
    if os.path.exists(out) and not os.path.isdir(out):
        raise runfolder.RunFolderError(f"--out {out!r} is a file, not a folder")
    cfg_path = os.path.join(out, "config.json")
    if not resume:
        # a new run into a folder holding another would mix the two: the checkpoints' steps are not newer, so none
        # would be saved, and a later --resume would restore the earlier run under this run's config
        held = [n for n in (("phase_b",) if phases == "b" else ("config.json", "status.json", "phase_a", "phase_b"))
                if os.path.exists(os.path.join(out, n))]
        if held:
            raise runfolder.RunFolderError(
                f"--out {out!r} holds a run ({', '.join(held)}): --resume continues it; give another --out, or "
                "delete the folder to start again")
    if resume:
        if not os.path.exists(cfg_path):
            raise runfolder.RunFolderError(f"--resume: {cfg_path} does not exist (no run to resume)")
        try:
            old = config_lib.load(cfg_path)
        except config_lib.ConfigError as exc:
            raise runfolder.RunFolderError(f"--resume: {exc}") from None
        d = {k: v for k, v in config_lib.diff(old, cfg).items() if k not in _extensions(old, cfg)}
        if d:
            shown = ", ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in d.items())
            raise runfolder.RunFolderError(
                f"--resume with a config that differs from the run's config.json: {shown}")



def _extensions(old: config_lib.Config, new: config_lib.Config) -> set:
    """The config fields by which ``new`` extends the run of ``old``: more iterations of a phase."""
    return {f"phase_{p}.iterations" for p in ("a", "b")
            if getattr(new, f"phase_{p}").iterations > getattr(old, f"phase_{p}").iterations}



def _reopen_extended(out: str, cfg: config_lib.Config, done: set, log) -> None:
    """On a resume that asks for more iterations: reopen the extended phase (and what follows it), which then
    continues from its last checkpoint exactly as a run started with that many iterations would."""
    ext = _extensions(config_lib.load(os.path.join(out, "config.json")), cfg)
    if "phase_a.iterations" in ext and ("b" in done or os.path.isdir(os.path.join(out, "phase_b"))):
        raise runfolder.RunFolderError("--resume with more phase (a) iterations after phase (b) started: phase (b) "
                                       "learned from the shorter phase (a); start a new run folder instead")
    for field, reopen in (("phase_a.iterations", {"a"}), ("phase_b.iterations", {"b", "eval"})):
        if field in ext and done & reopen:
            log(f"extending the run: {field} {getattr(cfg, field.split('.')[0]).iterations}; "
                f"{', '.join(sorted(done & reopen))} reopened")
            done -= reopen



def run(cfg: config_lib.Config | None = None, out: str = "runs/default", *, phases: str = "both",
        resume: bool = False, checkpoint_every: int = 10, log=print, command: list[str] | None = None) -> RunResult:
    """The paper's pipeline into the run folder ``out`` (see the module docstring); returns a :class:`RunResult`.

    ``phases``: "a", "b" (from the folder's phase_a/policy.npz) or "both". ``resume`` continues from the newest
    checkpoints and skips finished phases (the config must equal the folder's config.json).
    """
    cfg = config_lib.default_config() if cfg is None else cfg
    # "auto" physics becomes the backend it stands for here (C MuJoCo on the CPU), so that config.json names it and a
    # resume on another machine is refused rather than continued on other physics
    backend = cfg.task.backend
    if backend == "auto" and distributed.process_count() > 1 and not physics_lib.shardable("auto"):
        backend = "mjx"  # C MuJoCo splits over processes only with one device each and the native engine
    cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, backend=physics_lib.resolve(backend)))
    if distributed.process_count() > 1 and not physics_lib.shardable(cfg.task.backend):
        raise config_lib.ConfigError(
            f"task.backend c splits over the {distributed.process_count()} processes only with one JAX device per "
            "process (--host-devices 1) and the native engine (MJX_BALLCUP_C_ENGINE ffi or auto, a C++ compiler); "
            "or use --task.backend mjx")
    if phases not in ("a", "b", "both"):
        raise ValueError(f"phases must be a, b or both, got {phases!r}")
    build.check_fits(cfg)
    if cfg.phase_b.restarts > 1:
        raise config_lib.ConfigError(f"phase_b.restarts {cfg.phase_b.restarts}: the best of several runs per seed is a "
                                     "study's (mjx-ballcup sweep, mb.sweep: it keeps every run and the choice); learn "
                                     "runs one per seed")
    distributed.check_same({k: v for k, (v, _) in config_lib.leaves(cfg).items()} | dict(
        phases=phases, resume=resume, checkpoint_every=checkpoint_every), "configs")
    out = distributed.run_folder(out)  # over several processes: process k > 0 writes out/process_k
    _check_folder(out, cfg, resume, phases)
    with runfolder.folder_lock(out):
        _check_folder(out, cfg, resume, phases)  # again, now that no other writer can change the folder
        return _run_locked(cfg, out, phases, resume, checkpoint_every, log, command)



def _run_locked(cfg, out, phases, resume, checkpoint_every, log, command) -> RunResult:
    t0 = time.perf_counter()
    status = runfolder.read_json(os.path.join(out, "status.json"), {}, damaged=log) if resume else {}
    lost = []  # the finished phases are skipped on a resume with their summary; with a damaged one every phase is
    # taken up again from its newest checkpoint (a finished phase: its last, nothing to run) and summarised anew
    if resume:
        runfolder.read_json(os.path.join(out, "summary.json"), {}, damaged=lambda m: (log(m), lost.append(m)))
    done = set() if lost else set(status.get("finished_phases", []))
    if resume:
        _reopen_extended(out, cfg, done, log)
        for ph in ("a", "b"):  # a finished phase whose policy file is gone: written again from its final checkpoint
            if ph in done and not os.path.exists(os.path.join(out, f"phase_{ph}", "policy.npz")):
                log(f"phase ({ph}) finished, but its policy.npz is missing: rebuilt from its final checkpoint")
                done.discard(ph)
        before = len((runfolder.read_json(os.path.join(out, "meta.json"), {}, damaged=log) or {}).get("devices", []))
        if before and before != len(jax.devices()):
            log(f"resuming on {len(jax.devices())} host device(s), the run started on {before}: the checkpoints hold "
                "no device layout, but the batch splits differently: float32 rounding differs and grows through the "
                "contacts, so the result may differ from an uninterrupted run as much as a run on the other device "
                "count does (measured: about 1e-5 of the largest coupling gain after one resumed tiny iteration)")
    config_lib.save(cfg, os.path.join(out, "config.json"))
    provenance.record_invocation(out, [phases] + (["resume"] if resume else []), command=command,
                                 damaged=log if resume else None)
    runfolder.set_status(out, "running", finished_phases=sorted(done))
    try:
        summary = _run(cfg, out, phases, resume, checkpoint_every, log, done)
    except BaseException as exc:  # SIGINT and SIGTERM (the CLI turns it into KeyboardInterrupt) included
        stopped = isinstance(exc, KeyboardInterrupt)
        why = "interrupted: --resume continues" if stopped else f"{type(exc).__name__}: {exc}"[:500]
        runfolder.set_status(out, "interrupted" if stopped else "failed", finished_phases=sorted(done), error=why)
        raise
    summary["invocation"] = _invocation_cost(t0)  # this invocation's (a resume's: its own)
    runfolder.write_json(os.path.join(out, "summary.json"), summary)
    runfolder.set_status(out, "finished", finished_phases=sorted(done))
    policy = os.path.join(out, "phase_b" if phases in ("b", "both") else "phase_a", "policy.npz")
    return RunResult(out, cfg, policy, summary)



def _invocation_cost(t0: float) -> dict:
    """Wall-clock seconds since ``t0`` (the run folder locked: imports and jax's start-up not counted) and the
    process's peak resident memory so far (getrusage: KiB on Linux)."""
    import resource

    return dict(wall_s=round(time.perf_counter() - t0, 2),
                max_rss_mib=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))


def _run(cfg, out, phases, resume, checkpoint_every, log, done: set) -> dict:
    env = build.load_env(cfg)
    coupled = build.coupled_config(cfg)
    sum_path = os.path.join(out, "summary.json")
    summary = (runfolder.read_json(sum_path, {}, damaged=lambda m: None) or {}) if resume else {}
    common = dict(checkpoint_every=checkpoint_every, log=log)

    def finish(phase):
        done.add(phase)
        runfolder.set_status(out, "running", finished_phases=sorted(done))
        runfolder.write_json(sum_path, summary)

    if phases in ("a", "both"):
        if "a" in done:
            log("phase (a): finished earlier, skipped")
        else:
            demo = demo_lib.load(cfg.task.demonstration)
            weights, prim = build.imitate(coupled, demo)
            _, sig = build.nominal_rollout(env, coupled, coupling.PolicyParams(weights, prim), cfg.rollout,
                                     backend=cfg.task.backend)
            imitation_success = bool(sig.success)
            log(f"imitation: first nominal attempt return {float(sig.ret):.3g}, ball in cup: {imitation_success}")
            runfolder.write_json(os.path.join(out, "imitation.json"), dict(nominal_return=float(sig.ret),
                                                                 nominal_success=imitation_success))
            res = phase_run.run_phase("a", out, cfg, cfg.phase_a, env, coupled, weights, prim, resume=resume, **common)
            traj, sig = build.nominal_rollout(env, coupled, res.params, cfg.rollout, backend=cfg.task.backend)
            np.savez(os.path.join(out, "phase_a", "nominal.npz"),
                     **{k: np.asarray(v) for k, v in traj._asdict().items() if v is not None})
            summary["phase_a"] = res.info | dict(imitation_success=imitation_success,
                                                 final_nominal_success=bool(sig.success),
                                                 final_nominal_return=float(sig.ret))
            log(f"phase (a): nominal success {bool(sig.success)} after {res.info['trials']} trials")
            finish("a")
    if phases in ("b", "both"):
        path_a = os.path.join(out, "phase_a", "policy.npz")
        coupled_a, params_a, _ = policyfile.load_policy(path_a)
        if "b" in done:
            log("phase (b): finished earlier, skipped")
        else:
            weights, prim = build.phase_b_start(env, cfg, coupled_a, params_a, log=log)
            res = phase_run.run_phase("b", out, cfg, cfg.phase_b, env, coupled_a, weights, prim, resume=resume,
                                      **common)
            summary["phase_b"] = res.info
            finish("b")
        if cfg.evaluation.num and "eval" not in done:
            _, params_b, _ = policyfile.load_policy(os.path.join(out, "phase_b", "policy.npz"))
            log(f"held-out evaluation ({cfg.evaluation.num} starts of seed {cfg.evaluation.seed} per row):")
            t0 = time.perf_counter()
            variants = build.evaluation_variants(cfg, coupled_a, params_a.weights, params_b, cfg.evaluation.couplings)
            n = cfg.evaluation.num
            ev = evaluation.make_evaluator(env, coupled_a, cfg.rollout, backend=cfg.task.backend,
                                sharding=rollout_lib.sharding_for(n + (-n) % len(jax.devices())),
                                perceived=cfg.task.perceived, uncertain=cfg.task.uncertain)
            rows = evaluation.success_rows(ev, variants, cfg.evaluation.noise_scales, n, cfg.evaluation.seed,
                                cfg.task.alpha, log=log, perception=cfg.perception_params(),
                                model=cfg.model_params())
            runfolder.write_json(os.path.join(out, "eval.json"), dict(seed=cfg.evaluation.seed, rows=rows,
                                                            policy="phase_b/policy.npz"))
            summary["evaluation"] = dict(seconds=time.perf_counter() - t0, learned={
                f"x{r['noise_scale']:g}": r["success_rate"] for r in rows if r["coupling"] == "learned"})
            finish("eval")
    runfolder.write_json(sum_path, summary)
    log(f"wrote {out}/summary.json")
    return summary

