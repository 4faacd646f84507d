"""Sweeps: a base config, a grid of settings and seeds, learned, evaluated on test starts, stored and reported.

``sweep(cfg, grid={"phase_b.strategy.sigma": [0.5, 1.0]}, seeds=10, out="runs/sigma")`` (``mjx-ballcup sweep``):

- every combination of the grid's values is a **value** of the study (the first one is the reference the others
  are compared with); a number given for a per-group field (a strategy's ``sigma``) scales the base config's
  numbers (0.5: half the std of every searched group, the frozen ones stay frozen);
- phase (a) runs once per distinct phase-(a) setting (once in all when only phase (b) is swept), with all seeds
  as one program; phase (b) starts from its first seed's policy with ybar refitted, as ``mjx-ballcup learn`` does;
- values whose phase (b) differs only in the strategy's traced numbers run, with all seeds, as ONE vmapped program
  (``phase_run.sweep_in_folder``); values that change shapes run as one program each;
- every value's and seed's final policy is evaluated at each noise level of ``cfg.evaluation.noise_scales`` on
  ``cfg.evaluation.num`` test starts of ``cfg.evaluation.seed`` (with the couplings of ``cfg.evaluation.couplings``:
  'none' and 'hand' once per value, on the policy phase (b) starts from); with ``phase_b.restarts`` K > 1 a seed's
  final policy is the best of its K runs on validation starts (:mod:`mjx_ballcup.restarts`; rows ``kind`` 'restart');
- every measurement is a row of the study's store (:mod:`mjx_ballcup.store`): a rerun with the same study runs
  nothing that finished and measures only the missing rows (a new noise level: only that level); a rerun with other
  sizes is refused; the report (:mod:`mjx_ballcup.report`) is generated from the rows.

Layout of ``out``: rows.jsonl (the store: its header, the study's definition and key fields, then the rows), meta.json
(provenance and every invocation), report.md, table.json, curves.png, robustness.png (heldout.png with points), and
runs/ (the run folders: phase a, phase b programs, their checkpoints and policies; not evidence, kept out of git).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import NamedTuple

import numpy as np

from mjx_ballcup import build, coupling, evaluation, phase_run, policyfile, provenance, report, runfolder, strategies
from mjx_ballcup import config as config_lib
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import physics as physics_lib
from mjx_ballcup import restarts as restarts_lib
from mjx_ballcup import seeds as seeds_lib
from mjx_ballcup import store as store_lib
from mjx_ballcup.study_values import Value, values_from, values_of

KEY_FIELDS = ("study", "kind", "phase", "group", "value", "seed", "coupling", "level", "test_seed", "num",
              "iteration")
CURVE_METRICS = ("mean_policy_success", "mean_policy_return", "mean_policy_log_return", "success_rate",
                 "mean_return")


class SweepResult(NamedTuple):
    out: str
    values: list  # [Value]
    table: dict  # table.json


def _phase_a_key(cfg: config_lib.Config, kernels: bool = True):
    """What phase (a) depends on: everything but phase (b), the evaluation and the PD coupling phase (b) starts from
    (``kernels`` False: nor the number of coupling kernels, which a start policy's coupling carries over to)."""
    base = config_lib.Config()
    prim = dataclasses.replace(cfg.primitive, coupling_init=base.primitive.coupling_init,
                               hand_kp=base.primitive.hand_kp, hand_kd=base.primitive.hand_kd,
                               hand_t_on=base.primitive.hand_t_on, **({} if kernels else dict(
                                   num_coupling_kernels=base.primitive.num_coupling_kernels)))
    return config_lib.to_dict(dataclasses.replace(cfg, phase_b=base.phase_b, evaluation=base.evaluation,
                                                  primitive=prim)).__repr__()


def _without_conditions(cfg: config_lib.Config) -> config_lib.Config:
    """``cfg`` without its task's perception and uncertain model: from a start policy they act on phase (b) and the
    evaluation alone (values may differ in them, as a study of conditions does)."""
    from mjx_ballcup import perception, uncertainty

    plain = {n: None for n in (*perception.SETTINGS, *uncertainty.SETTINGS)}
    return dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, **plain))


def _program_key(cfg: config_lib.Config):
    """Values with the same key run as one program (their phase (b) differs only in the strategy's traced numbers)."""
    rest = dataclasses.replace(cfg, phase_b=dataclasses.replace(cfg.phase_b, strategy=None))
    return repr((rest, strategies.program_key(cfg.phase_b.strategy)))


def study_definition(name: str, cfg: config_lib.Config, values: list[Value], *, start=None, phases: str = "both",
                     points=()) -> dict:
    """What every row of the study shares (the store's fixed settings): all but the noise levels (``cfg`` has
    none)."""
    out = dict(study=name, base=config_lib.to_dict(cfg), seeds=[cfg.seed + i for i in range(cfg.seeds)],
               values=[dict(index=v.index, label=v.label, changes={k: list(x) if isinstance(x, tuple) else x
                                                                  for k, x in v.changes.items()}) for v in values],
               test_seed=cfg.evaluation.seed, num=cfg.evaluation.num, couplings=list(cfg.evaluation.couplings))
    if start is not None:  # the keys of a plain sweep stay as they were: its store opens unchanged
        out["start"] = start
    if phases != "both":
        out["phases"] = phases
    if points:
        out["points"] = list(points)
    return out


def _check(cfg, values, start, phases, points) -> None:
    if phases not in ("a", "both"):
        raise config_lib.ConfigError(f"phases must be 'a' or 'both', got {phases!r}")
    if start is not None and phases == "a":
        raise config_lib.ConfigError("a study from a start policy runs phase (b): give phases='both'")
    if start is not None and len({_phase_a_key(_without_conditions(v.config), kernels=False) for v in values}) > 1:
        raise config_lib.ConfigError("the values differ in a phase (a) setting, but phase (a) is not run: phase (b) "
                                     f"starts from {start!r}")
    if list(points) != sorted(set(points)) or any(int(p) != p or p < 1 for p in points):
        raise config_lib.ConfigError(f"points must be rising whole numbers >= 1, got {list(points)}")
    for v in values:
        if points and v.config.phase_b.restarts > 1:
            raise config_lib.ConfigError(f"value {v.index} has phase_b.restarts {v.config.phase_b.restarts}: a study "
                                         "with points evaluates one run per seed (give restarts 1, or no points)")
        if points and points[-1] >= v.config.phase_b.iterations:
            raise config_lib.ConfigError(f"points {list(points)}: each must be below value {v.index}'s "
                                         f"phase_b.iterations ({v.config.phase_b.iterations}), its last evaluation")


def _start_policy(start: str, coupled, values) -> tuple[coupling.PolicyParams, dict]:
    """The policy phase (b) starts from (a file or a shipped name) and what the study records of it; its coupling
    must carry over to each value's coupling kernels (phase (b) starts from primitive.coupling_init's coupling, the
    nominal rollout that refits ybar from the file's on them)."""
    import hashlib

    path = policyfile.resolve(start)
    coupled_file, params, _ = policyfile.load_policy(path)
    if dataclasses.replace(coupled_file, num_coupling_kernels=coupled.num_coupling_kernels) != coupled:
        raise config_lib.ConfigError(f"the start policy {start!r} was made with another primitive or timing than "
                                     f"the study's config: {coupled_file} against {coupled}")
    for m in sorted({v.config.primitive.num_coupling_kernels for v in values}):
        try:
            coupling.with_kernels(dataclasses.replace(coupled, num_coupling_kernels=m), params.weights)
        except ValueError as e:
            raise config_lib.ConfigError(f"the start policy {start!r} has {coupled_file.num_coupling_kernels} "
                                         f"coupling kernels, the study {m}: {e}") from None
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:16]
    # a shipped policy by its name; a file by its base name (no machine's path in the evidence)
    return params, dict(policy=start if path != start else os.path.basename(start), sha256=digest)


def _curve_rows(name, phase, group, value, res: phase_run.PhaseResult, seeds: list[int], **extra) -> list[dict]:
    rows = []
    n_it = len(next(iter(res.metrics.values())))
    cols = {k: np.asarray(res.metrics[k], float).reshape(n_it, -1) for k in CURVE_METRICS if k in res.metrics}
    per = res.info["rollouts_per_iteration"]
    for s_i, s in enumerate(seeds):
        for it in range(n_it):
            rows.append(dict(study=name, kind="curve", phase=phase, group=group, value=value, seed=s, coupling=None,
                             level=None, test_seed=None, num=None, iteration=it + 1, trials=(it + 1) * per,
                             **{k: float(c[it, s_i if c.shape[1] > 1 else 0]) for k, c in cols.items()}, **extra))
    return rows


def _eval_row(name, group, value, seed, which, r, test_seed, iteration=None, trials=None) -> dict:
    """An evaluation row; ``iteration`` None: the final policy, else the mean policy at that phase-(b) iteration
    (``trials`` rollouts in)."""
    return dict(study=name, kind="eval", phase="b", group=group, value=value, seed=seed, coupling=which,
                level=float(r["noise_scale"]), test_seed=test_seed, num=int(r["n"]), iteration=iteration,
                successes=int(r["successes"]), success_rate=float(r["success_rate"]), ci95=list(r["ci95"]),
                mean_return=float(r["mean_return"]), diverged=int(r["diverged"]),
                **({} if iteration is None else dict(trials=int(trials))))


def sweep(cfg: config_lib.Config, grid: dict | None = None, *, out: str, values: dict | None = None,
          seeds: int | None = None, name: str = "sweep", start: str | None = None, phases: str = "both",
          points=(), checkpoint_every: int = 10, log=print, command: list[str] | None = None,
          figures: bool = True) -> SweepResult:
    """Run the study (see the module docstring) into ``out``; returns the values and the report's table.

    ``grid``: {dotted field: [values]} (values as numbers or as the command line's text), every combination a
    value; or ``values``: {label: {dotted field: value}}, named values. ``seeds`` overrides ``cfg.seeds``.
    ``start``: a policy file or a shipped policy's name phase (b) starts from (its ybar refitted, the coupling of
    ``primitive.coupling_init``), phase (a) not run. ``phases``: 'a' runs phase (a) only (its learning curves and
    the trials to a first and to a consistent nominal success), 'both' the pipeline. ``points``: phase (b)
    iterations (below ``phase_b.iterations``) at which each seed's mean policy is evaluated too, on the same test
    starts (a held-out learning curve); one run extended point by point, the same numbers as one run to the end.
    Every program checkpoints each ``checkpoint_every`` iterations (with points: at each point), and a rerun after a
    kill continues a program from its last checkpoint. ``figures`` False: the report's numbers only (table.json,
    report.md).
    """
    if seeds is not None:
        cfg = dataclasses.replace(cfg, seeds=int(seeds))
    cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, backend=physics_lib.resolve(cfg.task.backend)))
    levels = tuple(float(x) for x in cfg.evaluation.noise_scales)
    if phases != "a" and (not levels or cfg.evaluation.num < 1):
        raise config_lib.ConfigError("a sweep evaluates its policies: give evaluation.num >= 1 and at least one "
                                     "evaluation.noise_scales level")
    # the levels are what a rerun may add: the configs the programs run with hold none (a finished program stays so)
    cfg = dataclasses.replace(cfg, evaluation=dataclasses.replace(cfg.evaluation, noise_scales=()))
    if (grid is None) == (values is None):
        raise config_lib.ConfigError("a sweep takes a grid or named values, one of the two")
    vals = values_of(cfg, grid) if grid is not None else values_from(cfg, values)
    for v in vals:
        build.check_fits(v.config)
    points = tuple(int(p) for p in points)
    _check(cfg, vals, start, phases, points)
    start_params = None
    if start is not None:
        start_params, start = _start_policy(start, build.coupled_config(cfg), vals)
    fixed = study_definition(name, cfg, vals, start=start, phases=phases, points=points)
    with runfolder.folder_lock(out):
        store = store_lib.Store.open(out, KEY_FIELDS, fixed, growable=("values",))  # values appended: run them
        if store.rows() and store.dropped:
            log(f"{store.path}: {store.dropped} line cut short by a kill dropped; it is measured again")
        provenance.record_invocation(out, ["sweep"], physics=cfg.task.backend, command=command)
        _Run(out, cfg, vals, levels, store, name, log, checkpoint_every, phases, points, start_params).all()
        table = report.write(out, log=log, figures=figures)
    return SweepResult(out, vals, table)


def policy(out: str, value: int, seed: int, phase: str = "b") -> str:
    """The path of a study's policy: value ``value``'s final phase-(b) policy of learning seed ``seed`` (phase
    'a': that seed's phase-(a) policy of the value's group); a PolicyFileError names what is missing (run folders
    are not kept with the evidence)."""
    try:
        study = report.read_study(out)
    except store_lib.StoreError as exc:
        raise policyfile.PolicyFileError(str(exc)) from None
    seeds = study["seeds"]
    if seed not in seeds:
        raise policyfile.PolicyFileError(f"{out}: seed {seed} is not a learning seed of the study ({seeds})")
    # with restarts (mjx_ballcup.restarts) a seed's policy is its chosen run, of a program of K x the seeds
    tried = [r for r in store_lib.Store.read(out).rows() if phase == "b" and r["kind"] == "restart"
             and r["value"] == value]
    n = len(seeds) * max(1, len(tried) // len(seeds))
    run = next((r["seed"] for r in tried if r["for_seed"] == seed and r["chosen"]), seed) - seeds[0]
    runs = os.path.join(out, "runs")
    for name in sorted(os.listdir(runs)) if os.path.isdir(runs) else []:
        meta = runfolder.read_json(os.path.join(runs, name, "meta.json"), {}) or {}
        if name.startswith(phase) and value in meta.get("values", []):
            folder = os.path.join(runs, name, f"phase_{phase}")
            swept = phase == "b" and len(meta["values"]) > 1  # values x seeds in one program
            i = meta["values"].index(value) * n + run if swept else run
            return phase_run.policy_path(folder, i, seeds[0], n if swept else None)
    raise policyfile.PolicyFileError(f"{out}: no run folder of value {value}'s phase ({phase}) (run folders are not "
                                     "kept in git: rerun the study to make them)")


class _Run:
    """One sweep's programs and evaluations (state shared by its steps: the store, the ETA)."""

    def __init__(self, out, cfg, values, levels, store, name, log, checkpoint_every, phases, points, start_params):
        self.out, self.cfg, self.values, self.levels, self.store, self.name = out, cfg, values, levels, store, name
        self.log, self.every, self.phases, self.points, self.start_params = (log, checkpoint_every, phases, points,
                                                                             start_params)
        self.env = build.load_env(cfg)
        self.coupled = build.coupled_config(cfg)
        self.seed_list = [cfg.seed + i for i in range(cfg.seeds)]
        self.eval_s, self.evaluated, self.to_evaluate = 0.0, 0, 0  # seconds evaluating, policy-rows done, planned
        self.reference = {}  # (coupling, level, start, settings) -> rows of a coupling without learning

    def all(self) -> None:
        groups: dict = {}
        for v in self.values:
            groups.setdefault(_phase_a_key(v.config), []).append(v)
        if self.phases == "both":  # the ETA's plan: the rows still to evaluate (not those stored earlier)
            self.to_evaluate = sum(self.planned(g, v) for g, members in enumerate(groups.values()) for v in members)
        for g, members in enumerate(groups.values()):
            self.coupled = build.coupled_config(members[0].config)  # (a group's values share their primitive)
            programs: dict = {}
            for v in members:  # with points every value is a run of its own (extended point by point)
                programs.setdefault(_program_key(v.config) if not self.points else v.index, []).append(v)
            # a program whose rows are all stored runs no more (its run folder may be gone: it is not evidence)
            todo = {p: vs for p, vs in enumerate(programs.values())
                    if self.phases == "both" and not all(self.finished(g, v) for v in vs)}
            if self.start_params is not None:
                params_a = self.start_params._replace(weights=coupling.with_kernels(self.coupled,
                                                                                   self.start_params.weights))
            elif todo or self.phases == "a" and self.store.missing(self.curve_keys("a", g, None, members[0]), None):
                params_a = self.phase_a(g, members)
            else:
                self.log(f"phase (a), group {g}: every row is stored")
            for p, vs in enumerate(programs.values()):
                if p in todo:
                    left = self.unfinished(g, p, vs)
                    self.phase_b(g, p, left, params_a, "" if left == vs else "_" + "_".join(
                        str(v.index) for v in left))
                elif self.phases == "both":
                    self.log(f"phase (b), program {g}.{p}: every row of values {[v.index for v in vs]} is stored")

    def curve_keys(self, phase, g, value, v) -> list[dict]:
        n = (v.config.phase_a if phase == "a" else v.config.phase_b).iterations
        return [dict(study=self.name, kind="curve", phase=phase, group=g, value=value, seed=s, coupling=None,
                     level=None, test_seed=None, num=None, iteration=it + 1) for s in self.seed_list for it in range(n)]

    def unfinished(self, g, p, vs) -> list:
        """The values of program ``p`` to run: all of them, unless some finished and its run folder is not theirs
        (values appended to the study later, or the folder gone): then those left, as a program of their own."""
        done = [v for v in vs if self.finished(g, v)]
        meta = runfolder.read_json(os.path.join(self.out, "runs", f"b{g}_{p}", "meta.json"), {}) or {}
        if not done or meta.get("values") == [v.index for v in vs]:
            return vs
        return [v for v in vs if v not in done]

    def planned(self, g, v) -> int:
        """The policy-rows value ``v`` lacks, at the end and at the points (a learned coupling's: one per seed)."""
        return sum(len(lvls) * (len(self.seed_list) if c == "learned" else 1)
                   for n in (*self.points, None) for c, lvls in self.wanted(g, v, n).items())

    def finished(self, g, v) -> bool:
        """Whether value ``v`` has every row: its phase-(b) learning curves and its evaluations (at the end and at
        the points)."""
        return (not self.store.missing(self.curve_keys("b", g, v.index, v))
                and not any(self.wanted(g, v, n) for n in (*self.points, None)))

    def phase_a(self, g, members) -> coupling.PolicyParams:
        first = members[0].config
        self.log(f"phase (a), group {g} (values {[v.index for v in members]}):")
        demo = demo_lib.load(first.task.demonstration)
        w0, prim0 = build.imitate(self.coupled, demo)
        self.imitation(g, first, demo, coupling.PolicyParams(w0, prim0))
        res = phase_run.run_in_folder(os.path.join(self.out, "runs", f"a{g}"), first, "a", self.env, self.coupled,
                                      w0, prim0, log=self.log, checkpoint_every=self.every,
                                      values=[v.index for v in members])
        if self.store.missing(self.curve_keys("a", g, None, members[0])):  # (stored: for the values first run)
            self.store.add(_curve_rows(self.name, "a", g, None, res, self.seed_list,
                                       values=[v.index for v in members]))
        return res.params

    def imitation(self, g, cfg, demo, params) -> None:
        """A row of what phase (a) starts from: the teacher's miss at the rim, the imitated primitive's through
        the arm and the OSC law (its nominal rollout), once per group."""
        key = dict(study=self.name, kind="imitation", phase="a", group=g, value=None, seed=None, coupling=None,
                   level=None, test_seed=None, num=None, iteration=None)
        if not self.store.missing([key]):
            return
        traj, sig = build.nominal_rollout(self.env, self.coupled, params, cfg.rollout, backend=cfg.task.backend)
        miss = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731  (NaN: never comes down through)
        self.store.add([key | dict(
            demonstration=os.path.basename(demo_lib.resolve(cfg.task.demonstration)), success=bool(sig.success),
            imitation_miss_m=miss(demo_lib.rim_miss(self.env, traj.cup_pos, traj.ball_pos, traj.cup_rot)),
            teacher_miss_m=miss(demo_lib.rim_miss(self.env, demo.cup, demo.ball)))])

    def phase_b(self, g, p, vs, params_a, suffix="") -> None:
        cfg0 = restarts_lib.program_config(vs[0].config)  # (with restarts: K x the seeds, each a plain run)
        weights, prim = build.phase_b_start(self.env, cfg0, self.coupled, params_a, log=self.log)
        folder = os.path.join(self.out, "runs", f"b{g}_{p}{suffix}")
        self.log(f"phase (b), program {g}.{p}: values {[v.index for v in vs]} x {self.cfg.seeds} seed(s)")
        args = (self.env, self.coupled, weights, prim)
        tag = dict(values=[v.index for v in vs])  # in the run folder's meta.json (study.policy finds it)
        if self.points:
            n_end = cfg0.phase_b.iterations
            for n in self.points:
                if not self.wanted(g, vs[0], iteration=n):
                    continue
                at = dataclasses.replace(cfg0, phase_b=dataclasses.replace(cfg0.phase_b, iterations=n))
                res = phase_run.extend_in_folder(folder, at, *args, log=self.log, checkpoint_every=n_end, **tag)
                self.evaluate(g, p, vs[0], res, params_a, weights, prim, iteration=n,
                              trials=n * cfg0.phase_b.trials_per_iteration)
            results = ([phase_run.run_in_folder(folder, cfg0, "b", *args, log=self.log, **tag)]
                       if phase_run.is_finished_folder(folder, cfg0) else
                       [phase_run.extend_in_folder(folder, cfg0, *args, log=self.log, checkpoint_every=n_end, **tag)])
        elif len(vs) > 1:
            results = phase_run.sweep_in_folder(folder, cfg0, "b", [restarts_lib.program_config(v.config).phase_b
                                                                    for v in vs], *args,
                                                log=self.log, checkpoint_every=self.every, **tag)
        else:
            results = [phase_run.run_in_folder(folder, cfg0, "b", *args, log=self.log, checkpoint_every=self.every,
                                               **tag)]
        for v, res in zip(vs, results, strict=True):
            if v.config.phase_b.restarts > 1:
                res = self.choose(g, v, res)
            self.store.add(_curve_rows(self.name, "b", g, v.index, res, self.seed_list))
            self.evaluate(g, p, v, res, params_a, weights, prim)

    def choose(self, g, v, res) -> phase_run.PhaseResult:
        """Each seed's best of the value's restarts (:mod:`mjx_ballcup.restarts`), scored on the validation starts
        once (the rows ``kind`` 'restart' of every run, the chosen ones marked) and read back from the store."""
        cfg, lvl, per_seed = v.config, restarts_lib.level(v.config), restarts_lib.run_seeds(v.config)
        runs = [s for seed_runs in per_seed for s in seed_runs]
        key = lambda s: dict(study=self.name, kind="restart", phase="b", group=g, value=v.index, seed=s,  # noqa: E731
                             coupling="learned", level=lvl, test_seed=seeds_lib.VALIDATION_SEED,
                             num=evaluation.starts_at(lvl, cfg.phase_b.restart_starts, cfg.perception_params(),
                                                      cfg.model_params()), iteration=None)
        if self.store.missing([key(s) for s in runs]):
            self.log(f"value {v.index} ({v.label}): {len(runs)} runs scored on {cfg.phase_b.restart_starts} "
                     f"validation starts at x{lvl:g} (the best of {cfg.phase_b.restarts} per seed kept)")
            rows = restarts_lib.score(self.env, self.coupled, cfg, res)
            by_run = {cfg.seed + r["policy"]: r for r in rows}
            chosen = restarts_lib.choose(cfg, [by_run[s]["success_rate"] for s in sorted(by_run)],
                                         [by_run[s]["mean_return"] for s in sorted(by_run)])
            self.store.add([_eval_row(self.name, g, v.index, s, "learned", by_run[s], seeds_lib.VALIDATION_SEED)
                            | dict(key(s), restart=k, for_seed=self.seed_list[j], chosen=s - cfg.seed in chosen)
                            for j, seed_runs in enumerate(per_seed)
                            for k, s in enumerate(seed_runs)])
        stored = {r["seed"]: r for r in self.store.rows() if r["kind"] == "restart" and r["value"] == v.index
                  and r["group"] == g}
        kept = [next(k for k, s in enumerate(seed_runs) if stored[s]["chosen"]) for seed_runs in per_seed]
        self.log(f"value {v.index} ({v.label}): restarts kept " + ", ".join(
            f"{seed}: {k}" for seed, k in zip(self.seed_list, kept, strict=True)))
        return phase_run.take_runs(res, [seed_runs[k] - cfg.seed for seed_runs, k in zip(per_seed, kept,
                                                                                         strict=True)])

    def wanted(self, g, v, iteration=None) -> dict:
        """{coupling: [levels]} of the rows value ``v`` lacks (the reference couplings only at the end)."""
        have = self.store.keys()  # the file read once for every coupling and level of this value
        cam, model = v.config.perception_params(), v.config.model_params()
        couplings = v.config.evaluation.couplings if iteration is None else ["learned"]
        want = {c: [lvl for lvl in self.levels if self.store.missing([dict(
            study=self.name, kind="eval", phase="b", group=g, value=v.index, seed=s if c == "learned" else None,
            coupling=c, level=lvl, test_seed=self.cfg.evaluation.seed,
            num=evaluation.starts_at(lvl, self.cfg.evaluation.num, cam, model),
            iteration=iteration) for s in (self.seed_list if c == "learned" else [None])], have)] for c in couplings}
        return {c: lv for c, lv in want.items() if lv}

    def evaluate(self, g, p, v, res, params_a, weights, prim, iteration=None, trials=None) -> None:
        want = self.wanted(g, v, iteration)
        todo = sum(len(x) for x in want.values())
        at = "" if iteration is None else f" at iteration {iteration}"
        if not todo:
            self.log(f"value {v.index} ({v.label}){at}: every evaluation row is stored")
            return
        ev = self.cfg.evaluation
        for c, lvls in want.items():
            if c == "learned":
                policies, seeds_of = res.all_params, self.seed_list
            else:
                start = coupling.PolicyParams(weights, prim)
                policies = [build.evaluation_variants(v.config, self.coupled, params_a.weights, start, [c])[c]]
                seeds_of = [None]
            for lvl in lvls:
                t0 = time.perf_counter()
                # values with the same start (and PD gains, rollout, physics, perception) share these rows
                ref_key = (c, lvl, phase_run.digest((params_a.weights, prim)),
                           repr((build.hand_gains(v.config), v.config.rollout, v.config.task.backend,
                                 v.config.task.alpha, v.config.perception_params(), v.config.model_params())))
                shared = self.reference.get(ref_key) if c != "learned" else None
                rows = shared or evaluation.success_by_level(
                    self.env, self.coupled, v.config.rollout, policies, [lvl], ev.num, ev.seed,
                    backend=v.config.task.backend, alpha=v.config.task.alpha, perception=v.config.perception_params(),
                    model=v.config.model_params())
                if c != "learned":
                    self.reference[ref_key] = rows
                self.store.add([_eval_row(self.name, g, v.index, seeds_of[r["policy"]], c, r, ev.seed, iteration,
                                          trials) for r in rows])
                self.evaluated += len(policies)
                took = time.perf_counter() - t0
                self.eval_s += took
                rates = " ".join(f"{100 * r['success_rate']:.1f}" for r in rows)
                # the evaluations' own time only (the learning of values still to run is not in it)
                eta = (self.eval_s / self.evaluated) * max(0, self.to_evaluate - self.evaluated)
                self.log(f"  value {v.index} ({v.label}){at}, {c}, noise x{lvl:g}: success % per seed {rates} "
                         f"({took:.1f} s; evaluations left about {eta:.0f} s)")
