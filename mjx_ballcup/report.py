"""A study's report, generated from its store alone (:mod:`mjx_ballcup.store`): ``table.json`` (every number),
``report.md`` (the tables), ``curves.png`` (learning curves, median and range over seeds) and ``robustness.png``
(success against start noise, IQM with its 95 % interval; both drawn by :mod:`mjx_ballcup.study_figures`).
``mjx-ballcup report DIR`` regenerates them; the same rows give the same files (the bootstrap has a fixed seed).

Per noise level and value: median (min, max) and the interquartile mean [stratified-bootstrap 95 % CI] of the
seeds' success rates; against the first value: the probability of improvement [95 % CI], the exact permutation p of
the means and Holm's adjustment over every comparison of the table (:mod:`mjx_ballcup.stats`).
"""

from __future__ import annotations

import os
import shlex

import numpy as np

from mjx_ballcup import runfolder, stats, study_figures
from mjx_ballcup import seeds as seeds_lib
from mjx_ballcup import store as store_lib
from mjx_ballcup.study_figures import REFERENCE_NAMES
from mjx_ballcup.study_figures import complete as _complete


def fmt_p(p: float) -> str:
    return f"{p:.3f}" if p >= 0.001 else "< 0.001"


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def table(study: dict, rows: list[dict]) -> dict:
    """table.json of a study (its definition, :func:`read_study`) from its store's rows."""
    seeds = list(study["seeds"])
    values = study["values"]
    ev = [r for r in rows if r["kind"] == "eval" and r["iteration"] is None]  # the final policies
    learned = {(r["value"], r["level"], r["seed"]): r for r in ev if r["coupling"] == "learned"}
    levels = sorted({r["level"] for r in ev})
    cells, comparisons = [], []
    for lvl in levels:
        by_value = {}
        for v in values:
            got = [learned.get((v["index"], lvl, s)) for s in seeds]
            if any(g is None for g in got):
                continue  # not measured for every seed (yet): left out of the table
            rates = [g["success_rate"] for g in got]
            by_value[v["index"]] = rates
            cells.append(dict(level=lvl, value=v["index"], label=v["label"], n_starts=got[0]["num"],
                              per_seed=rates, **stats.summarize(rates)))
        ref = values[0]["index"]
        for v in values[1:] if len(seeds) > 1 else []:  # one seed per value: nothing to test between them
            if v["index"] in by_value and ref in by_value:
                c = stats.compare(by_value[v["index"]], by_value[ref])
                comparisons.append(dict(level=lvl, value=v["index"], against=ref, **c))
    for c, h in zip(comparisons, stats.holm([c["permutation_p"] for c in comparisons]), strict=True):
        c["holm_p"] = h
    reference = [dict(level=r["level"], value=r["value"], coupling=r["coupling"], n_starts=r["num"],
                      success_rate=r["success_rate"], ci95=r["ci95"])
                 for r in sorted(ev, key=lambda r: (r["level"], r["value"], r["coupling"]))
                 if r["coupling"] != "learned"]
    extra = {}
    if study.get("start"):
        extra["start"] = study["start"]
    phase_a = _phase_a(rows, values, seeds)
    if phase_a:
        extra["phase_a"] = phase_a
        if len(phase_a) > 1 and len(seeds) > 1:
            extra["phase_a_comparisons"] = _phase_a_comparisons(phase_a)
    if any(r["kind"] == "restart" for r in rows):
        extra["restarts"] = _restarts(rows)
    if study.get("points"):
        extra["points"] = study["points"]
        extra["heldout"] = _heldout(rows, values, seeds, reference)
        lvl = min((lv for lv in levels if lv > 0), default=None)
        extra["first_match"] = [dict(value=r["value"], coupling=r["coupling"], level=lvl, trials=first,
                                     median=_median_of(first))
                                for r in reference if r["level"] == lvl and r["coupling"] != "none"
                                for first in [_first_match(extra["heldout"], r["value"], lvl, r)] if first]
    return dict(study=study["study"], seeds=seeds, test_seed=study["test_seed"], values=values, levels=levels,
                cells=cells, comparisons=comparisons, reference=reference, **extra,
                statistics=dict(iqm="mean of the middle 50 % of the seeds' rates (a quarter cut from each end)",
                                iqm_ci95=f"percentile interval of a stratified bootstrap, {stats.BOOTSTRAP_REPS} "
                                         "resamples, seed 0",
                                prob_improvement="P(a seed of the value beats a seed of the first value), ties "
                                                 "count half; its interval by bootstrap as the IQM's",
                                permutation_p="two-sided permutation test of the difference of the means, exact "
                                              "(scipy.stats.permutation_test)",
                                holm_p=f"Holm's step-down adjustment over the table's {len(comparisons)} comparisons"))


def _restarts(rows: list[dict]) -> list[dict]:
    """Per value and learning seed: its restarts' validation success (mjx_ballcup.restarts) and the one kept."""
    out = {}
    for r in sorted((r for r in rows if r["kind"] == "restart"), key=lambda r: (r["value"], r["for_seed"],
                                                                                  r["restart"])):
        e = out.setdefault((r["value"], r["for_seed"]), dict(value=r["value"], seed=r["for_seed"], level=r["level"],
                                                             n_starts=r["num"], starts_seed=r["test_seed"], runs=[]))
        e["runs"].append(dict(restart=r["restart"], seed=r["seed"], success_rate=r["success_rate"],
                              mean_return=r["mean_return"]))
        if r["chosen"]:
            e["kept"] = r["restart"]
    return list(out.values())


def _restart_lines(t: dict) -> list[str]:
    if not t.get("restarts"):
        return []
    k = max(len(e["runs"]) for e in t["restarts"])
    e0 = t["restarts"][0]
    lines = ["", "## Restarts: each seed's policy the best of its runs on validation starts (%)", "",
             f"Each run's final policy on {e0['n_starts']} {seeds_lib.role(e0['starts_seed'])} starts of seed "
             f"{e0['starts_seed']} at x{e0['level']:g} (the training noise); the kept run in bold (ties: the higher "
             "mean return, then the first restart). The held-out table above is the kept runs'.", "",
             "| value | seed | " + " | ".join(f"restart {i}" for i in range(k)) + " |", "|---|---|" + "---|" * k]
    for e in t["restarts"]:
        cells = [(f"**{pct(x['success_rate'])}**" if x["restart"] == e["kept"] else pct(x["success_rate"]))
                 + f" (seed {x['seed']})" for x in e["runs"]]
        lines.append(f"| {e['value']} | {e['seed']} | " + " | ".join(cells) + " |")
    return lines


def _phase_a(rows: list[dict], values: list[dict], seeds: list[int]) -> list[dict]:
    """Per phase-(a) group: trials to the first nominal success of the mean policy and to consistent success
    (it and every later iteration succeed; stats.first_and_consistent), per seed, from the curve rows."""
    out = []
    label = {v["index"]: v["label"] for v in values}
    for g in sorted({r["group"] for r in rows if r["kind"] == "curve" and r["phase"] == "a"}):
        rr = [r for r in rows if r["kind"] == "curve" and r["phase"] == "a" and r["group"] == g]
        its, get = _complete(rr, seeds)
        if not its:
            continue
        per_trial = get[(seeds[0], its[0])]["trials"] // its[0]
        first, consistent, final = [], [], []
        for s in seeds:
            f, c = stats.first_and_consistent([get[(s, i)]["mean_policy_success"] for i in its])
            first.append(None if f is None else f * per_trial)
            consistent.append(None if c is None else c * per_trial)
            final.append(float(get[(s, its[-1])]["mean_policy_success"]))
        # the final log-return orders runs that all miss (stores written before it was recorded lack it)
        logs = [get[(s, its[-1])].get("mean_policy_log_return") for s in seeds]
        members = rr[0].get("values")
        im = next((r for r in rows if r["kind"] == "imitation" and r["group"] == g), None)
        out.append(dict(group=g, values=members, labels=[label[i] for i in members] if members else None,
                        **({} if im is None else dict(imitation={k: im[k] for k in (
                            "demonstration", "teacher_miss_m", "success", "imitation_miss_m")})),
                        trials=its[-1] * per_trial, trials_per_iteration=per_trial, first=first,
                        consistent=consistent, final_success=final,
                        **({} if None in logs else dict(final_log_return=[float(x) for x in logs])),
                        median_first=_median_of(first), median_consistent=_median_of(consistent)))
    return out


def _phase_a_comparisons(phase_a: list[dict]) -> list[dict]:
    """Every phase-(a) group against the first on the trials to consistent success (a seed never consistent counted
    as one iteration beyond the budget; fewer is better): the probability that a seed of the group gets there sooner
    than one of the first (ties half, with its bootstrap interval), the permutation p and Holm's adjustment over the
    family."""
    def trials(a):
        over = a["trials"] + a["trials_per_iteration"]
        return np.array([over if c is None else c for c in a["consistent"]], float)

    first = trials(phase_a[0])
    out = [dict(group=a["group"], against=phase_a[0]["group"], **stats.compare(-trials(a), -first))
           for a in phase_a[1:]]
    for c, h in zip(out, stats.holm([c["permutation_p"] for c in out]), strict=True):
        c["holm_p"] = h
    return out


def _median_of(x: list) -> float | None:
    """The median over seeds of a 'trials to' number, a seed that never got there (None) counted as beyond the
    budget, above every other: None when the median itself lies beyond it (half the seeds or more never there)."""
    m = float(np.median([np.inf if v is None else v for v in x]))
    return None if not np.isfinite(m) else m


def _heldout(rows: list[dict], values: list[dict], seeds: list[int], reference: list[dict]) -> list[dict]:
    """The held-out learning curve: per value, point (and the end) and level the seeds' success, their summary,
    and per reference coupling the seeds at or above the lower end of its 95 % Wilson interval."""
    ev = [r for r in rows if r["kind"] == "eval" and r["coupling"] == "learned"]
    end = {}  # value -> trials at the end of phase (b), from its curve rows
    for r in rows:
        if r["kind"] == "curve" and r["phase"] == "b":
            end[r["value"]] = max(end.get(r["value"], 0), r["trials"])
    out = []
    for v in values:
        i = v["index"]
        points = sorted({r["iteration"] for r in ev if r["value"] == i and r["iteration"] is not None})
        for it in points + [None]:
            for lvl in sorted({r["level"] for r in ev if r["value"] == i}):
                got = {r["seed"]: r for r in ev if r["value"] == i and r["iteration"] == it and r["level"] == lvl}
                if any(s not in got for s in seeds) or (it is None and i not in end):
                    continue
                rates = [got[s]["success_rate"] for s in seeds]
                refs = {r["coupling"]: r for r in reference if r["value"] == i and r["level"] == lvl}
                out.append(dict(value=i, iteration=it, trials=end[i] if it is None else got[seeds[0]]["trials"],
                                level=lvl, per_seed=rates, **stats.summarize(rates),
                                matching={c: sum(x >= r["ci95"][0] for x in rates) for c, r in refs.items()}))
    return out


def _first_match(heldout: list[dict], value: int, level: float, ref: dict) -> list:
    """Per seed, the trials at the first point where its success is at or above ``ref``'s lower 95 % bound."""
    pts = sorted((h for h in heldout if h["value"] == value and h["level"] == level), key=lambda h: h["trials"])
    return [next((h["trials"] for h in pts if h["per_seed"][s] >= ref["ci95"][0]), None)
            for s in range(len(pts[0]["per_seed"]))] if pts else []


def markdown(t: dict, invocations: list | None = None, figures: bool = True) -> str:
    """report.md of a table."""
    values = t["values"]
    label = {v["index"]: v["label"] for v in values}
    comp = {(c["level"], c["value"]): c for c in t["comparisons"]}
    n_starts = sorted({c["n_starts"] for c in t["cells"] if c["level"] != 0})
    at_zero = sorted({c["n_starts"] for c in t["cells"] if c["level"] == 0})  # 1 unless a camera or model draws
    zero = "; level 0: the nominal start, n = 1" if at_zero in ([], [1]) else (
        f"; level 0: the nominal start, {', '.join(map(str, at_zero))} starts, each with its own draws")
    lines = [f"# Study `{t['study']}`", "",
             f"{len(values)} value(s) x {len(t['seeds'])} learning seed(s) ({t['seeds'][0]} .. {t['seeds'][-1]})"
             + (f"; each final policy evaluated on {', '.join(map(str, n_starts)) or 'no'} "
                f"{seeds_lib.role(t['test_seed'])} starts of seed "
                f"{t['test_seed']} per noise level (x the paper's start stds{zero})."
                if t["cells"] else "; phase (a) only."), "",
             "Values: " + "; ".join(f"{v['index']}: `{v['label']}`" for v in values) + ".", ""]
    if t.get("start"):
        lines += [f"Phase (b) starts from the policy `{t['start']['policy']}` (sha256 {t['start']['sha256']}, its "
                  "ybar refitted); phase (a) is not run.", ""]
    lines += _phase_a_lines(t)
    if not t["cells"]:
        return "\n".join(lines + _footer(t, invocations, figures)) + "\n"
    lines += ["## Held-out success of the learned coupling (%)", "",
             f"| noise | value | median (min, max) | IQM [95 % CI] | P(improves on value {values[0]['index']}) "
             "[95 % CI] | permutation p | Holm p |", "|---|---|---|---|---|---|---|"]
    for c in t["cells"]:
        k = comp.get((c["level"], c["value"]))
        vs = (f"{k['prob_improvement']:.2f} [{k['prob_improvement_ci95'][0]:.2f}, "
              f"{k['prob_improvement_ci95'][1]:.2f}] | {fmt_p(k['permutation_p'])} | {fmt_p(k['holm_p'])}"
              if k else "(reference) | | ")
        lines.append(f"| x{c['level']:g} | {c['value']}: `{label[c['value']]}` | {pct(c['median'])} "
                     f"({pct(c['min'])}, {pct(c['max'])}) | {pct(c['iqm'])} [{pct(c['iqm_ci95'][0])}, "
                     f"{pct(c['iqm_ci95'][1])}] | {vs} |")
    if t["reference"]:
        lines += ["", "## The couplings phase (b) starts from, without learning (%, 95 % Wilson interval)", "",
                  "| noise | values | coupling | success [95 % CI] |", "|---|---|---|---|"]
        same = {}  # values whose start is the same policy measured alike share a line
        for r in t["reference"]:
            key = (r["level"], r["coupling"], r["success_rate"], tuple(r["ci95"]), r["n_starts"])
            same.setdefault(key, []).append(r["value"])
        for (lvl, c, rate, ci, n), vals in same.items():
            lines.append(f"| x{lvl:g} | {', '.join(map(str, vals))} | {c} | {pct(rate)} [{pct(ci[0])}, {pct(ci[1])}] "
                         f"of {n} |")
    lines += _heldout_lines(t) + _restart_lines(t)
    s = t["statistics"]
    lines += ["", "Statistics: IQM, the " + s["iqm"] + "; its interval, the " + s["iqm_ci95"] + ". P(improves): "
              + s["prob_improvement"] + ". Permutation p: " + s["permutation_p"] + "; Holm p: " + s["holm_p"] + "."]
    return "\n".join(lines + _footer(t, invocations, figures)) + "\n"


def _footer(t: dict, invocations, figures: bool = True) -> list[str]:
    figs = ["curves.png"] + (["robustness.png"] if t["cells"] else []) + (["heldout.png"] if t.get("heldout") else [])
    drawn = f"{', '.join(f'`{f}`' for f in figs[:-1])} and `{figs[-1]}` are" if len(figs) > 1 else "`curves.png` is"
    lines = ["", "Every number here is in `table.json`, computed from the rows of `rows.jsonl` by "
             + (f"`mjx-ballcup report FOLDER`; {drawn} drawn from the same rows." if figures else
                "`mjx-ballcup report FOLDER`, which draws the figures from the same rows (none kept in this folder).")]
    if invocations:
        lines += ["", "Commands that measured these rows (a rerun measures only the missing ones):", ""]
        lines += [f"- `{shlex.join([os.path.basename(inv['command'][0])] + inv['command'][1:])}`"  # as typed
                  for inv in invocations if inv.get("command")]
    return lines


def _trials(x) -> str:
    return "not within the budget" if x is None else f"{x:g}"


def _phase_a_lines(t: dict) -> list[str]:
    if not t.get("phase_a"):
        return []
    lines = ["## Phase (a): trials to a nominal success of the mean policy", ""]
    if any("imitation" in a for a in t["phase_a"]):
        cm = lambda x: "never comes down through the rim" if x is None else f"{100 * x:.1f} cm"  # noqa: E731
        lines += ["What phase (a) starts from (the ball's distance from the cup's centre where it comes down through "
                  "the rim plane):", "", "| values | demonstration | teacher | imitation through the arm |",
                  "|---|---|---|---|"]
        for a in t["phase_a"]:
            if "imitation" in a:
                im = a["imitation"]
                lines.append(f"| {', '.join(map(str, a['values'] or []))} | {im['demonstration']} | "
                             f"{cm(im['teacher_miss_m'])} | {'in' if im['success'] else 'miss'}, "
                             f"{cm(im['imitation_miss_m'])} |")
        lines.append("")
    comp = {c["group"]: c for c in t.get("phase_a_comparisons", [])}
    head = " | consistent sooner than the first: P [95 % CI]; p; Holm p" if comp else ""
    lines += ["| values | budget (trials) | to the first success: median; per seed | to consistent success: median; "
              f"per seed | seeds successful at the end{head} |", "|---|---|---|---|---|" + ("---|" if comp else "")]
    for a in t["phase_a"]:
        who = ", ".join(f"{i}: `{lab}`" for i, lab in zip(a["values"], a["labels"], strict=True)) if a["values"] \
            else ("every value" if len(t["phase_a"]) == 1 else f"group {a['group']}")
        per = lambda xs: ", ".join("-" if x is None else str(x) for x in xs)  # noqa: E731
        k = comp.get(a["group"])
        vs = "" if not comp else " - |" if k is None else (
            f" {k['prob_improvement']:.2f} [{k['prob_improvement_ci95'][0]:.2f}, {k['prob_improvement_ci95'][1]:.2f}]; "
            f"{fmt_p(k['permutation_p'])}; {fmt_p(k['holm_p'])} |")
        lines.append(f"| {who} | {a['trials']} | {_trials(a['median_first'])}; {per(a['first'])} | "
                     f"{_trials(a['median_consistent'])}; {per(a['consistent'])} | "
                     f"{sum(x >= 1 for x in a['final_success'])} of {len(a['final_success'])} |{vs}")
    return lines + ["", "Consistent: the mean policy's nominal rollout succeeds at that iteration and every later "
                    "one; - : not within the budget (counted as beyond it: the median is not within the budget where "
                    "half the seeds or more never got there)."
                    + (" Sooner than the first: the probability that a seed gets there in fewer trials than one of "
                       "the first group (ties half; a seed never there one iteration beyond the budget), two-sided "
                       "exact permutation p of the mean trials, Holm's adjustment over the groups." if comp else ""),
                    ""]


def _heldout_lines(t: dict) -> list[str]:
    if not t.get("heldout"):
        return []
    refs = sorted({c for h in t["heldout"] for c in h["matching"]})
    label = {v["index"]: v["label"] for v in t["values"]}
    levels = sorted({h["level"] for h in t["heldout"]})
    cell = {(h["value"], h["trials"], h["level"]): h for h in t["heldout"]}
    rows = sorted({(h["value"], h["trials"]) for h in t["heldout"]})
    lines = ["", "## Held-out success during learning (%)", "",
             f"Each seed's mean policy at phase (b) iterations {t['points']} and at the end, on the same "
             f"{seeds_lib.role(t['test_seed'])} starts: the median (min, max) over seeds per level (every IQM with its "
             "interval is in `table.json`). Seeds matching a coupling: at or above the lower end of its 95 % Wilson "
             "interval at that level, per level.", "",
             "| value | trials | " + " | ".join(f"x{lv:g}" for lv in levels) + " | "
             + " | ".join(f"seeds matching {REFERENCE_NAMES.get(c, c)} ({' / '.join(f'x{lv:g}' for lv in levels)})"
                          for c in refs) + " |",
             "|---|---|" + "---|" * (len(levels) + len(refs))]
    for v, trials in rows:
        hs = [cell.get((v, trials, lv)) for lv in levels]
        n = next(len(h["per_seed"]) for h in hs if h)
        lines.append(f"| {v}: `{label[v]}` | {trials} | "
                     + " | ".join(f"{pct(h['median'])} ({pct(h['min'])}, {pct(h['max'])})" if h else "" for h in hs)
                     + " | " + " | ".join(" / ".join(str(h["matching"].get(c, "-")) if h else "-" for h in hs)
                                          + f" of {n}" for c in refs) + " |")
    if t.get("first_match"):
        lines.append("")
    for m in t.get("first_match", []):
        per = ", ".join("-" if x is None else str(x) for x in m["trials"])
        lines.append(f"Trials until a seed first matches {REFERENCE_NAMES.get(m['coupling'], m['coupling'])} at "
                     f"x{m['level']:g}, value {m['value']}: {per} (median {_trials(m['median'])}).")
    return lines


def read_study(out: str) -> dict:
    """The study in ``out``: what every row of its store shares (study.sweep's definition, in its store's header); a
    StoreError when ``out`` holds no study, or one of another kind (a policy under conditions: its own report)."""
    fixed = store_lib.Store.read(out).fixed
    if fixed.get("kind") is not None:
        raise store_lib.StoreError(f"{out} holds a {fixed['kind']!r} study, not a sweep: `mjx-ballcup report {out}` "
                                   "writes its report")
    return fixed


def write(out: str, log=print, figures: bool = True) -> dict:
    """table.json, report.md, curves.png and robustness.png of the study in ``out``, from its store (``figures``
    False: the two files of numbers only); returns the table. A StoreError when ``out`` holds no study."""
    study = read_study(out)
    rows = store_lib.Store.read(out).rows()
    t = table(study, rows)
    runfolder.write_json(os.path.join(out, "table.json"), t)
    invocations = (runfolder.read_json(os.path.join(out, "meta.json"), {}) or {}).get("invocations", [])
    drawn = figures or os.path.exists(os.path.join(out, "curves.png"))  # (a folder regenerated without its figures)
    runfolder.write_text(os.path.join(out, "report.md"), markdown(t, invocations, figures=drawn))
    files = ["table.json", "report.md"]
    if figures:
        study_figures.plot_curves(t, rows, os.path.join(out, "curves.png"))
        files.append("curves.png")
    if figures and t["cells"]:
        study_figures.plot_robustness(t, os.path.join(out, "robustness.png"))
        files.append("robustness.png")
    if figures and t.get("heldout"):
        study_figures.plot_heldout(t, os.path.join(out, "heldout.png"))
        files.append("heldout.png")
    if log:
        log(f"wrote {', '.join(os.path.join(out, f) for f in files)}")
    return t
