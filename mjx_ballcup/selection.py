"""Tune, then test: each candidate's hyper-parameter chosen on validation starts, then learned again with fresh seeds
and measured once on test starts. The shape of a fair comparison of methods (every method searched the same way).

``tune_and_test(cfg, {"power": Candidate({}, "phase_b.strategy.sigma", (0.5, 1, 2)), "cem": Candidate(
{"phase_b.strategy.name": "cem"}, "phase_b.strategy.sigma", (0.25, 0.5, 1))}, out=..., tune_seeds=2, seeds=10,
validation=Starts(seeds.VALIDATION_SEED, 100, (4.0, 5.0)))``:

- **tune** (a study, :func:`mjx_ballcup.study.sweep`, in ``out/tune``): every candidate's values x ``tune_seeds``
  learning seeds (``tune_seed``, +1, ...), evaluated on the validation starts; one candidate's values that differ in
  traced numbers only run as one vmapped program. A value's score: the median over seeds of its mean success over
  the validation levels; with ``phases='a'``, the median trials to consistent nominal success (a seed never there
  counts as one iteration beyond the budget; fewer is better), then the median final nominal success, then the
  median final log-return of the mean policy (it still orders values whose runs all miss);
- **edges**: a best value at an edge of the values tried gets the next value beyond it (one step of the grid's
  ratio), appended to the tune study's values (it runs alone; the values before it stay as measured), up to
  ``extend_edges`` rounds; one still at an edge is flagged;
- **choice** (``out/choice.json``, recomputed from the tune study's store): per candidate every value tried with
  its score, the chosen one (the first value tried wins a tie), whether it lies at an edge;
- **test** (a study in ``out/test``): the chosen values as named values, learning seeds ``test_seed``, ... (none a
  tuning seed), on ``cfg.evaluation``'s test starts (and its reference couplings); its report compares every
  candidate with the first (probability of improvement, permutation p, Holm's adjustment).

``out/report.md`` holds the choice and the test study's tables; ``mjx-ballcup report OUT`` regenerates every file
from the stores. A rerun measures only what is missing; a rerun whose choice moved (a grid extended) is refused by the
test study's store rather than mixing two choices (remove ``out/test`` to test the new choice).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from typing import NamedTuple

import numpy as np

from mjx_ballcup import config as config_lib
from mjx_ballcup import report, runfolder, study
from mjx_ballcup import store as store_lib

TUNE, TEST, CHOICE = "tune", "test", "choice.json"


class Candidate(NamedTuple):
    changes: dict  # dotted field -> value: the candidate's fixed settings (its strategy, ...)
    field: str  # the hyper-parameter searched (a dotted field; a number for a tuple field scales the base's numbers)
    grid: tuple  # the values tried first, rising (a geometric grid: its ratio extends it)


class Starts(NamedTuple):
    seed: int  # the starts' seed
    num: int  # starts per noise level
    levels: tuple  # noise levels (x the paper's stds)


def _short(field: str) -> str:
    return field.rsplit(".", 1)[-1]


def _label(name: str, cand: Candidate, value: float) -> str:
    """A tune study's value label, 'cem sigma=0.5': the candidate's name, the field's last part and the value (ten
    significant digits: the value read back from the label is the one learned with)."""
    return f"{name} {_short(cand.field)}={value:.10g}"


def _check(cfg, candidates: dict, tune_seeds: int, seeds: int, tune_seed: int, test_seed: int,
           validation: Starts, extend_edges: int) -> None:
    if not candidates:
        raise config_lib.ConfigError("tune_and_test needs at least one candidate")
    for name, cand in candidates.items():
        if not isinstance(cand, Candidate):
            raise config_lib.ConfigError(f"candidate {name!r}: expected a selection.Candidate, got {cand!r}")
        grid = [float(v) for v in cand.grid]
        if len(grid) < 2 or grid != sorted(set(grid)) or grid[0] <= 0:
            raise config_lib.ConfigError(f"candidate {name!r}: its grid must be at least two positive rising "
                                         f"values, got {list(cand.grid)}")
        if cand.field in cand.changes:
            raise config_lib.ConfigError(f"candidate {name!r}: {cand.field} is both searched and fixed")
    if tune_seeds < 1 or seeds < 1 or extend_edges < 0:
        raise config_lib.ConfigError(f"tune_seeds and seeds must be >= 1 and extend_edges >= 0, got {tune_seeds}, "
                                     f"{seeds}, {extend_edges}")
    tuned = set(range(tune_seed, tune_seed + tune_seeds))
    if tuned & set(range(test_seed, test_seed + seeds)):
        raise config_lib.ConfigError(f"the test's learning seeds {test_seed}..{test_seed + seeds - 1} include "
                                     f"tuning seeds ({sorted(tuned)}): a test learns with seeds no tuning run used")
    if validation.seed == cfg.evaluation.seed:
        raise config_lib.ConfigError(f"the validation starts and the test starts share seed {validation.seed}: the "
                                     "test must be on starts the choice never saw")


def _score(table: dict, values: list[dict], phases: str) -> dict:
    """{value index: score (a list, compared in order; higher is better)} of a tune study's table."""
    out = {}
    if phases == "a":
        for g in table.get("phase_a", []):
            over = g["trials"] + g["trials_per_iteration"]  # never consistent: one iteration beyond the budget
            trials = [over if c is None else c for c in g["consistent"]]
            for i in g["values"] or []:
                out[i] = [-float(np.median(trials)), float(np.median(g["final_success"])),
                          float(np.median(g.get("final_log_return", [-np.inf])))]
        return out
    for v in values:
        cells = [c for c in table["cells"] if c["value"] == v["index"]]
        if cells:
            out[v["index"]] = [float(np.median(np.mean([c["per_seed"] for c in cells], axis=0)))]
    return out


def choice(out: str, candidates: dict, phases: str = "both", labels=None) -> dict:
    """choice.json's content from the tune study in ``out``: per candidate the values tried (with their scores),
    the chosen value, whether it lies at an edge of those tried. ``labels``: choose among those tune values only
    (what an edge round chose from, so a rerun asks each round for what it held then); all by default."""
    if _edge_rounds(out):
        raise store_lib.StoreError(f"{out} holds its edge rounds as studies of their own (the earlier layout: "
                                   f"{', '.join(_edge_rounds(out))}); selection.convert appends them to its tune study")
    tried = {name: [] for name in candidates}
    path = os.path.join(out, TUNE)
    if store_lib.exists(path):
        t = report.table(report.read_study(path), store_lib.Store.read(path).rows())  # the rows, not a derived file
        by_label = {v["label"]: v["index"] for v in t["values"]}
        scores = _score(t, t["values"], phases)
        for label, i in by_label.items():
            name, _, setting = label.rpartition(" ")
            if labels is not None and label not in labels:
                continue
            if name in candidates and setting.startswith(_short(candidates[name].field) + "=") and i in scores:
                tried[name].append(dict(value=float(setting.split("=", 1)[1]), score=scores[i]))
    out_d = {}
    for name, cand in candidates.items():
        vals = tried[name]
        if not vals:
            continue
        best = max(vals, key=lambda v: (v["score"], -vals.index(v)))
        xs = sorted(v["value"] for v in vals)
        out_d[name] = dict(field=cand.field, changes=cand.changes, grid=[float(g) for g in cand.grid], tried=vals,
                           chosen=best["value"], at_edge=len(xs) < 2 or best["value"] in (xs[0], xs[-1]))
    return out_d


def beyond_edge(tried: list[dict], grid) -> float | None:
    """The next value to try when the best of ``tried`` ({value, score}) lies at an edge of the values tried: one
    step of the grid's ratio beyond that edge; None when it lies inside (the first value tried wins a tie)."""
    best = max(tried, key=lambda v: (v["score"], -tried.index(v)))["value"]
    xs = sorted(v["value"] for v in tried)
    if len(xs) < 2 or xs[0] < best < xs[-1]:
        return None
    ratio = float(grid[1]) / float(grid[0])
    return float(best * ratio) if best == xs[-1] else float(best / ratio)


def _tune(tcfg, values: dict, out: str, name: str, kw: dict) -> None:
    """The tune study with ``values`` (the grid, then each round's values beyond an edge appended), run unless its
    store holds a longer list that begins with them (a rerun: a round is complete before the next is appended)."""
    held = (store_lib.head(out) or {}).get("fixed") or {}
    labels = [v["label"] for v in held.get("values", [])]
    if len(labels) > len(values) and labels[:len(values)] == list(values):
        return
    study.sweep(tcfg, values=values, out=out, name=f"{name}/{TUNE}", figures=False, **kw)


def _tune_cfg(cfg, validation: Starts, tune_seed: int, tune_seeds: int):
    ev = dataclasses.replace(cfg.evaluation, seed=int(validation.seed), num=int(validation.num),
                             noise_scales=tuple(float(x) for x in validation.levels), couplings=("learned",))
    return dataclasses.replace(cfg, seed=int(tune_seed), seeds=int(tune_seeds), evaluation=ev)


def tune_and_test(cfg: config_lib.Config, candidates: dict, *, out: str, validation: Starts, tune_seeds: int = 2,
                  seeds: int = 10, tune_seed: int = 0, test_seed: int = 100, extend_edges: int = 2,
                  test: bool = True, start: str | None = None, phases: str = "both", name: str = "selection", log=print,
                  command: list[str] | None = None) -> dict:
    """Tune every candidate on ``validation`` starts, then test the choices (see the module docstring); returns
    ``{"choice": ..., "test": the test study's table (None with ``test=False``: the tuning alone)}``. ``start`` and
    ``phases`` as :func:`study.sweep`'s."""
    _check(cfg, candidates, tune_seeds, seeds, tune_seed, test_seed, validation, extend_edges)
    convert(out, log=log)  # a folder of the earlier layout: its rounds appended to the tune study first
    tcfg = _tune_cfg(cfg, validation, tune_seed, tune_seeds)
    kw = dict(start=start, phases=phases, log=log, command=command)
    values = {_label(n, c, v): c.changes | {c.field: float(v)} for n, c in candidates.items() for v in c.grid}
    _tune(tcfg, values, os.path.join(out, TUNE), name, kw)
    for k in range(1, extend_edges + 1):
        chosen = choice(out, candidates, phases, labels=set(values))
        more = {n: beyond_edge(chosen[n]["tried"], c.grid) for n, c in candidates.items()}
        more = {n: v for n, v in more.items() if v is not None
                and v not in [t["value"] for t in chosen[n]["tried"]]}
        if not more:
            break
        log(f"beyond the edge (round {k}): " + ", ".join(f"{n} {_short(candidates[n].field)}={v:g}"
                                                       for n, v in more.items()))
        values |= {_label(n, candidates[n], v): candidates[n].changes | {candidates[n].field: v}
                   for n, v in more.items()}
        _tune(tcfg, values, os.path.join(out, TUNE), name, kw)
    chosen = choice(out, candidates, phases)
    runfolder.write_json(os.path.join(out, CHOICE), chosen)
    table = None
    if test:
        test_cfg = dataclasses.replace(cfg, seed=int(test_seed), seeds=int(seeds))
        table = study.sweep(test_cfg, values={n: c.changes | {c.field: chosen[n]["chosen"]}
                                              for n, c in candidates.items()},
                            out=os.path.join(out, TEST), name=f"{name}/{TEST}", **kw).table
    write_report(out, log=log)
    return dict(choice=chosen, test=table)


def _edge_rounds(out: str) -> list[str]:
    """The edge rounds of the earlier layout, each a study of its own (``out/tune_edge1``, ...)."""
    names = [d for d in os.listdir(out) if d.startswith(TUNE + "_edge") and store_lib.exists(os.path.join(out, d))] \
        if os.path.isdir(out) else []
    return sorted(names, key=lambda d: int(d.rsplit("edge", 1)[1]))


def convert(out: str, log=print) -> int:
    """A selection of the earlier layout made one tune study: each edge round's values (``out/tune_edgeK``) appended
    to the tune study's, with their rows (renumbered; with ``phases='a'`` each round's phase-(a) groups after the
    tune study's), the round folders removed. Returns the number of rounds appended (0: nothing to convert)."""
    rounds = _edge_rounds(out)
    if not rounds:
        return 0
    path = os.path.join(out, TUNE)
    tune = store_lib.Store.read(path)
    fixed, rows = dict(tune.fixed), tune.rows()
    phases, values = fixed.get("phases", "both"), list(fixed["values"])
    groups, add = len({r["group"] for r in rows}), []
    shared = lambda f: {k: v for k, v in f.items() if k not in ("study", "values")}  # noqa: E731
    for d in rounds:
        edge = store_lib.Store.read(os.path.join(out, d))
        diff = store_lib.first_difference(shared(edge.fixed), shared(fixed))
        erows = edge.rows()
        if diff or edge.key_fields != tune.key_fields:
            raise store_lib.StoreError(f"{out}/{d} holds rows of other settings than {path} ({diff and diff[0]}): "
                                       "it is not one of its edge rounds")
        if phases != "a" and {r["group"] for r in rows + erows} != {0}:
            raise store_lib.StoreError(f"{out}: its values differ in phase (a); convert its edge rounds by hand")
        off = len(values)
        values += [dict(v, index=v["index"] + off) for v in edge.fixed["values"]]
        for r in erows:
            r = dict(r, study=fixed["study"], value=None if r["value"] is None else r["value"] + off,
                     group=r["group"] + (groups if phases == "a" else 0))
            if "values" in r:
                r["values"] = [i + off for i in r["values"]]
            add.append(r)
        groups += len({r["group"] for r in erows}) if phases == "a" else 0
    store_lib.Store.open(path, tune.key_fields, fixed | {"values": values}, growable=("values",)).add(add)
    for d in rounds:
        shutil.rmtree(os.path.join(out, d))
    if log:
        log(f"{out}: the edge rounds {', '.join(rounds)} appended to its tune study (the earlier layout converted)")
    return len(rounds)


def _candidates_of(out: str) -> tuple[dict, str]:
    """The candidates and phases of the selection in ``out``, from its tune study's definition."""
    tune = report.read_study(os.path.join(out, TUNE))
    chosen = runfolder.read_json(os.path.join(out, CHOICE), {}) or {}
    cands = {n: Candidate(c["changes"], c["field"], tuple(c["grid"])) for n, c in chosen.items()}
    return cands, tune.get("phases", "both")


def is_selection(out: str) -> bool:
    return os.path.exists(os.path.join(out, CHOICE)) and os.path.isdir(os.path.join(out, TUNE))


def write_report(out: str, log=print, figures: bool = True) -> dict:
    """Every study's report in ``out`` regenerated from its store (the test study's with its figures unless
    ``figures`` is False; the tune study's numbers only: its choice is in ``out/report.md``), choice.json
    recomputed from the tune study's store and ``out/report.md`` (the choice, then the test study's report) written;
    returns the choice. A folder of the earlier layout (a study per edge round) is converted first (:func:`convert`)."""
    convert(out, log=log)
    for d in sorted(os.listdir(out)):
        if store_lib.exists(os.path.join(out, d)):
            report.write(os.path.join(out, d), log=log, figures=figures and d == TEST)
    cands, phases = _candidates_of(out)
    chosen = choice(out, cands, phases)
    runfolder.write_json(os.path.join(out, CHOICE), chosen)
    tune = report.read_study(os.path.join(out, TUNE))
    where = (f"the nominal start (phase (a)), learning seeds {tune['seeds']}; score: the median trials to consistent "
             "nominal success (a seed never there: the budget + 1 iteration), then the median final success (%), then "
             "the median final log-return of the mean policy"
             if phases == "a" else f"{tune['num']} validation starts per level of seed {tune['test_seed']}, learning "
             f"seeds {tune['seeds']}; score: the median over seeds of the mean success at the levels (%)")
    lines = ["# Tuned on validation, then tested on fresh seeds", "",
             f"Tuning: {where}. A choice at an edge of the values tried was extended beyond it (the next value "
             "appended to the tune study); one still at an edge is marked.", "",
             "| candidate | searched | values tried: score | chosen |", "|---|---|---|---|"]
    fmt = ((lambda sc: f"{-sc[0]:g} trials, {100 * sc[1]:.0f} %" + (
        f", log R {sc[2]:.4g}" if len(sc) > 2 and np.isfinite(sc[2]) else "")) if phases == "a"
           else (lambda sc: f"{100 * sc[0]:.1f}"))
    for n, c in chosen.items():
        scores = ", ".join(f"{t['value']:g}: {fmt(t['score'])}" for t in c["tried"])
        lines.append(f"| {n} | {_short(c['field'])} | {scores} | {c['chosen']:g}"
                     + (" (at an edge)" if c["at_edge"] else "") + " |")
    test_md = os.path.join(out, TEST, "report.md")
    if os.path.exists(test_md):
        with open(test_md) as f:
            lines += ["", "## Test (test/report.md)", "", *("#" + x if x.startswith("#") else x
                                                            for x in f.read().splitlines())]
    runfolder.write_text(os.path.join(out, "report.md"), "\n".join(lines) + "\n")
    if log:
        log(f"wrote {os.path.join(out, 'report.md')} and {os.path.join(out, CHOICE)}")
    return chosen


__all__ = ["Candidate", "Starts", "tune_and_test", "choice", "beyond_edge", "write_report", "is_selection", "convert"]
