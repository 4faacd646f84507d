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
  'none' and 'hand' once per value, on the policy phase (b) starts from);
- every measurement is a row of the study's store (:mod:`mjx_ballcup.store`): a rerun with the same study runs
  nothing that finished and measures only the missing rows (a new noise level: only that level); a rerun with other
  sizes is refused; the report (:mod:`mjx_ballcup.report`) is generated from the rows.

Layout of ``out``: study.json (the study), store.json + rows.jsonl (the store), meta.json (provenance and every
invocation), report.md, table.json, curves.png, robustness.png, and runs/ (the run folders: phase a, phase b
programs, their checkpoints and policies; not evidence, kept out of git).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import time
import types
import typing
from typing import NamedTuple

import numpy as np

from mjx_ballcup import build, coupling, evaluation, phase_run, provenance, report, runfolder, strategies
from mjx_ballcup import config as config_lib
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import physics as physics_lib
from mjx_ballcup import store as store_lib

KEY_FIELDS = ("study", "kind", "phase", "group", "value", "seed", "coupling", "level", "test_seed", "num",
              "iteration")
CURVE_METRICS = ("mean_policy_success", "mean_policy_return", "success_rate", "mean_return")
NOT_SWEPT = ("seed", "seeds")  # the seeds are the study's other axis (``seeds``)


class Value(NamedTuple):
    index: int
    label: str  # "phase_b.strategy.sigma=x0.5, phase_b.samples=8"
    changes: dict  # dotted field -> value, as given to config.override
    config: config_lib.Config


class SweepResult(NamedTuple):
    out: str
    values: list  # [Value]
    table: dict  # table.json


def _field(name: str) -> str:
    return name.strip().lstrip("-").replace("-", "_")


def _parse_one(field: str, text: str, hint, base):
    """One grid value of ``field`` from its text, by the field's type; a number for a tuple field scales ``base``."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)

    def number(t, kind=float):
        try:
            v = kind(t)
        except ValueError:
            raise config_lib.ConfigError(f"--grid {field}: expected {'a whole number' if kind is int else 'a number'}, "
                                         f"got {t!r}") from None
        if kind is float and not np.isfinite(v):
            raise config_lib.ConfigError(f"--grid {field}: {t!r} is not a finite number")
        return v

    if hint is bool:
        if text.lower() not in ("true", "false", "1", "0"):
            raise config_lib.ConfigError(f"--grid {field}: expected true or false, got {text!r}")
        return text.lower() in ("true", "1"), text
    if hint in (int, float):
        return number(text, hint), text
    if origin is tuple:
        if ":" in text:
            return tuple(number(t) for t in text.split(":")), text
        x = number(text)
        return tuple(x * b for b in base), f"x{text}"  # a scale of the base config's numbers
    if origin in (typing.Union, types.UnionType) and float in args:
        if ":" in text:
            return tuple(number(t) for t in text.split(":")), text
        return number(text), text
    if origin in (typing.Union, types.UnionType):
        return (None if text in ("", "none", "None") else text), text
    return text, text


def parse_grid(items) -> dict:
    """``["FIELD=V1,V2", ...]`` (the command line's ``--grid``) as {dotted field: ["V1", "V2"]}."""
    grid = {}
    for item in items:
        if "=" not in item:
            raise config_lib.ConfigError(f"--grid {item!r}: expected FIELD=V1,V2,...")
        name, vals = item.split("=", 1)
        field = _field(name)
        if field in grid:
            raise config_lib.ConfigError(f"--grid {field} given twice")
        texts = [t.strip() for t in vals.split(",")]
        if any(not t for t in texts):
            raise config_lib.ConfigError(f"--grid {field}: empty value in {vals!r}")
        grid[field] = texts
    return grid


def _typed(cfg: config_lib.Config, grid: dict) -> dict:
    """{field: [(value, label)]}: each value typed by its field (text parsed; tuple components joined by ':', e.g.
    ``0:300:15``; one number for a tuple field scales the base config's), ConfigError naming a bad field or value."""
    leaves = config_lib.leaves(cfg)
    if not grid:
        raise config_lib.ConfigError("a sweep needs at least one --grid FIELD=V1,V2,...")
    out = {}
    for field, vals in grid.items():
        field = _field(field)
        if field in NOT_SWEPT or field.startswith("evaluation."):
            raise config_lib.ConfigError(f"--grid {field}: not a setting a sweep varies (the seeds are --seeds, the "
                                         "noise levels --evaluation.noise-scales, the test starts the same for all)")
        if field not in leaves:
            raise config_lib.ConfigError(f"--grid: unknown setting {field!r}")
        vals = list(vals)
        if not vals:
            raise config_lib.ConfigError(f"--grid {field}: no values")
        base, hint = leaves[field]
        out[field] = [_parse_one(field, x if isinstance(x, str) else repr(x), hint, base)
                      if isinstance(x, str) or (typing.get_origin(hint) is tuple and isinstance(x, int | float))
                      else (x, str(x)) for x in vals]
    return out


def values_of(cfg: config_lib.Config, grid: dict) -> list[Value]:
    """Every combination of the grid's values (the first field varies slowest), as configs of the study."""
    grid = _typed(cfg, grid)
    out = []
    for i, combo in enumerate(itertools.product(*grid.values())):
        changes = {f: v for f, (v, _) in zip(grid, combo, strict=True)}
        label = ", ".join(f"{f}={lab}" for f, (_, lab) in zip(grid, combo, strict=True))
        vcfg = config_lib.override(cfg, changes)
        vcfg = dataclasses.replace(vcfg, task=dataclasses.replace(vcfg.task,
                                                                  backend=physics_lib.resolve(vcfg.task.backend)))
        out.append(Value(i, label, changes, vcfg))
    labels = [v.label for v in out]
    if len(set(map(str, (config_lib.to_dict(v.config) for v in out)))) < len(out):
        raise config_lib.ConfigError(f"two values of the grid give the same config: {labels}")
    return out


def _phase_a_key(cfg: config_lib.Config):
    """What phase (a) depends on: everything but phase (b), the evaluation and the PD coupling phase (b) starts from."""
    base = config_lib.Config()
    prim = dataclasses.replace(cfg.primitive, coupling_init=base.primitive.coupling_init,
                               hand_kp=base.primitive.hand_kp, hand_kd=base.primitive.hand_kd,
                               hand_t_on=base.primitive.hand_t_on)
    return config_lib.to_dict(dataclasses.replace(cfg, phase_b=base.phase_b, evaluation=base.evaluation,
                                                  primitive=prim)).__repr__()


def _program_key(cfg: config_lib.Config):
    """Values with the same key run as one program (their phase (b) differs only in the strategy's traced numbers)."""
    rest = dataclasses.replace(cfg, phase_b=dataclasses.replace(cfg.phase_b, strategy=None))
    return repr((rest, strategies.program_key(cfg.phase_b.strategy)))


def study_definition(name: str, cfg: config_lib.Config, values: list[Value]) -> dict:
    """What every row of the study shares (the store's fixed settings): all but the noise levels (``cfg`` has
    none)."""
    return dict(study=name, base=config_lib.to_dict(cfg), seeds=[cfg.seed + i for i in range(cfg.seeds)],
                values=[dict(index=v.index, label=v.label, changes={k: list(x) if isinstance(x, tuple) else x
                                                                   for k, x in v.changes.items()}) for v in values],
                test_seed=cfg.evaluation.seed, num=cfg.evaluation.num, couplings=list(cfg.evaluation.couplings))


def _curve_rows(name, phase, group, value, res: phase_run.PhaseResult, seeds: list[int]) -> list[dict]:
    rows = []
    n_it = len(next(iter(res.metrics.values())))
    cols = {k: np.asarray(res.metrics[k], float).reshape(n_it, -1) for k in CURVE_METRICS if k in res.metrics}
    per = res.info["rollouts_per_iteration"]
    for s_i, s in enumerate(seeds):
        for it in range(n_it):
            rows.append(dict(study=name, kind="curve", phase=phase, group=group, value=value, seed=s, coupling=None,
                             level=None, test_seed=None, num=None, iteration=it + 1, trials=(it + 1) * per,
                             **{k: float(c[it, s_i if c.shape[1] > 1 else 0]) for k, c in cols.items()}))
    return rows


def _eval_row(name, group, value, seed, which, r, test_seed) -> dict:
    return dict(study=name, kind="eval", phase="b", group=group, value=value, seed=seed, coupling=which,
                level=float(r["noise_scale"]), test_seed=test_seed, num=int(r["n"]), iteration=None,
                successes=int(r["successes"]), success_rate=float(r["success_rate"]), ci95=list(r["ci95"]),
                mean_return=float(r["mean_return"]), diverged=int(r["diverged"]))


def sweep(cfg: config_lib.Config, grid: dict, *, out: str, seeds: int | None = None, name: str = "sweep",
          checkpoint_every: int = 10, log=print, command: list[str] | None = None) -> SweepResult:
    """Run the study (see the module docstring) into ``out``; returns the values and the report's table.

    ``grid``: {dotted field: [values]} (values as numbers or as the command line's text); ``seeds`` overrides
    ``cfg.seeds``; every program checkpoints each ``checkpoint_every`` iterations, and a rerun after a kill continues
    a program from its last checkpoint.
    """
    if seeds is not None:
        cfg = dataclasses.replace(cfg, seeds=int(seeds))
    cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, backend=physics_lib.resolve(cfg.task.backend)))
    levels = tuple(float(x) for x in cfg.evaluation.noise_scales)
    if not levels or cfg.evaluation.num < 1:
        raise config_lib.ConfigError("a sweep evaluates its policies: give evaluation.num >= 1 and at least one "
                                     "evaluation.noise_scales level")
    # the levels are what a rerun may add: the configs the programs run with hold none (a finished program stays so)
    cfg = dataclasses.replace(cfg, evaluation=dataclasses.replace(cfg.evaluation, noise_scales=()))
    values = values_of(cfg, grid)
    fixed = study_definition(name, cfg, values)
    with runfolder.folder_lock(out):
        store = store_lib.Store.open(out, KEY_FIELDS, fixed)
        if store.rows() and store.dropped:
            log(f"{store.path}: {store.dropped} line cut short by a kill dropped; it is measured again")
        provenance.record_invocation(out, ["sweep"], physics=cfg.task.backend, command=command)
        runfolder.write_json(os.path.join(out, report.STUDY_FILE), fixed)
        _run(out, cfg, values, levels, store, name, log, checkpoint_every)
        table = report.write(out, log=log)
    return SweepResult(out, values, table)


def _run(out, cfg, values, levels, store, name, log, checkpoint_every) -> None:
    env = build.load_env(cfg)
    coupled = build.coupled_config(cfg)
    seed_list = [cfg.seed + i for i in range(cfg.seeds)]
    groups: dict = {}
    for v in values:
        groups.setdefault(_phase_a_key(v.config), []).append(v)
    t_start, evaluated, to_evaluate = time.perf_counter(), 0, None
    reference = {}  # (group, program, coupling, level) -> rows of a coupling without learning
    for g, members in enumerate(groups.values()):
        first = members[0].config
        log(f"phase (a), group {g} (values {[v.index for v in members]}):")
        demo = demo_lib.load(first.task.demonstration)
        w0, prim0 = build.imitate(coupled, demo)
        res_a = phase_run.run_in_folder(os.path.join(out, "runs", f"a{g}"), first, "a", env, coupled, w0, prim0,
                                        log=log, checkpoint_every=checkpoint_every)
        store.add(_curve_rows(name, "a", g, None, res_a, seed_list))
        programs: dict = {}
        for v in members:
            programs.setdefault(_program_key(v.config), []).append(v)
        for p, vs in enumerate(programs.values()):
            weights, prim = build.phase_b_start(env, vs[0].config, coupled, res_a.params, log=log)
            folder = os.path.join(out, "runs", f"b{g}_{p}")
            log(f"phase (b), program {g}.{p}: values {[v.index for v in vs]} x {cfg.seeds} seed(s)")
            if len(vs) > 1:
                results = phase_run.sweep_in_folder(folder, vs[0].config, "b", [v.config.phase_b for v in vs], env,
                                                    coupled, weights, prim, log=log, checkpoint_every=checkpoint_every)
            else:
                results = [phase_run.run_in_folder(folder, vs[0].config, "b", env, coupled, weights, prim, log=log,
                                                   checkpoint_every=checkpoint_every)]
            for v, res in zip(vs, results, strict=True):
                store.add(_curve_rows(name, "b", g, v.index, res, seed_list))
                # the rows this value lacks: learned per seed and level, the reference couplings per level
                have = store.keys()  # the file read once for every coupling and level of this value
                want = {c: [lvl for lvl in levels if store.missing([dict(
                    study=name, kind="eval", phase="b", group=g, value=v.index, seed=s if c == "learned" else None,
                    coupling=c, level=lvl, test_seed=cfg.evaluation.seed, num=1 if lvl == 0 else cfg.evaluation.num,
                    iteration=None) for s in (seed_list if c == "learned" else [None])], have)]
                    for c in v.config.evaluation.couplings}
                todo = sum(len(x) for x in want.values())
                if to_evaluate is None:
                    to_evaluate = todo * len(values)  # an estimate for the ETA: as many for every value
                if not todo:
                    log(f"value {v.index} ({v.label}): every evaluation row is stored")
                    continue
                start = coupling.PolicyParams(weights, prim)
                for c, lvls in want.items():
                    if not lvls:
                        continue
                    if c == "learned":
                        policies, seeds_of = res.all_params, seed_list
                    else:
                        policies = [build.evaluation_variants(v.config, coupled, res_a.params.weights, start, [c])[c]]
                        seeds_of = [None]
                    for lvl in lvls:
                        t0 = time.perf_counter()
                        shared = reference.get((g, p, c, lvl))  # the program's values share their start
                        rows = shared or evaluation.success_by_level(env, coupled, v.config.rollout, policies, [lvl],
                                                                     cfg.evaluation.num, cfg.evaluation.seed,
                                                                     backend=v.config.task.backend)
                        if c != "learned":
                            reference[(g, p, c, lvl)] = rows
                        store.add([_eval_row(name, g, v.index, seeds_of[r["policy"]], c, r, cfg.evaluation.seed)
                                   for r in rows])
                        evaluated += 1
                        done_s = time.perf_counter() - t_start
                        rates = " ".join(f"{100 * r['success_rate']:.1f}" for r in rows)
                        eta = (done_s / evaluated) * max(0, to_evaluate - evaluated)
                        log(f"  value {v.index} ({v.label}), {c}, noise x{lvl:g}: success % per seed {rates} "
                            f"({time.perf_counter() - t0:.1f} s; ETA {eta:.0f} s)")
