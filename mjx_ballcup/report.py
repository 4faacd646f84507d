"""A study's report, generated from its store alone (:mod:`mjx_ballcup.store`): ``table.json`` (every number),
``report.md`` (the tables), ``curves.png`` (learning curves, median and range over seeds) and ``robustness.png``
(success against start noise, IQM with its 95 % interval). ``mjx-ballcup report DIR`` regenerates them; the same
rows give the same files (the bootstrap has a fixed seed).

Per noise level and value: median (min, max) and the interquartile mean [stratified-bootstrap 95 % CI] of the
seeds' success rates; against the first value: the probability of improvement [95 % CI], the exact permutation p of
the means and Holm's adjustment over every comparison of the table (:mod:`mjx_ballcup.stats`).
"""

from __future__ import annotations

import os

import numpy as np

from mjx_ballcup import runfolder, stats
from mjx_ballcup import store as store_lib

STUDY_FILE = "study.json"
FILES = ("table.json", "report.md", "curves.png", "robustness.png")
REFERENCE_NAMES = {"hand": "PD coupling", "none": "no coupling"}


def fmt_p(p: float) -> str:
    return f"{p:.3f}" if p >= 0.001 else "< 0.001"


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def table(study: dict, rows: list[dict]) -> dict:
    """table.json of a study (study.json's dict) from its store's rows."""
    seeds = list(study["seeds"])
    values = study["values"]
    ev = [r for r in rows if r["kind"] == "eval"]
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
        for v in values[1:]:
            if v["index"] in by_value and ref in by_value:
                c = stats.compare(by_value[v["index"]], by_value[ref])
                comparisons.append(dict(level=lvl, value=v["index"], against=ref, **c))
    for c, h in zip(comparisons, stats.holm([c["permutation_p"] for c in comparisons]), strict=True):
        c["holm_p"] = h
    reference = [dict(level=r["level"], value=r["value"], coupling=r["coupling"], n_starts=r["num"],
                      success_rate=r["success_rate"], ci95=r["ci95"])
                 for r in sorted(ev, key=lambda r: (r["level"], r["value"], r["coupling"]))
                 if r["coupling"] != "learned"]
    return dict(study=study["study"], seeds=seeds, test_seed=study["test_seed"], values=values, levels=levels,
                cells=cells, comparisons=comparisons, reference=reference,
                statistics=dict(iqm="mean of the middle 50 % of the seeds' rates (a quarter cut from each end)",
                                iqm_ci95=f"percentile interval of a stratified bootstrap, {stats.BOOTSTRAP_REPS} "
                                         "resamples, seed 0",
                                prob_improvement="P(a seed of the value beats a seed of the first value), ties "
                                                 "count half; its interval by bootstrap as the IQM's",
                                permutation_p="two-sided permutation test of the difference of the means, exact "
                                              "(scipy.stats.permutation_test)",
                                holm_p=f"Holm's step-down adjustment over the table's {len(comparisons)} comparisons"))


def markdown(t: dict, invocations: list | None = None) -> str:
    """report.md of a table."""
    values = t["values"]
    label = {v["index"]: v["label"] for v in values}
    comp = {(c["level"], c["value"]): c for c in t["comparisons"]}
    n_starts = sorted({c["n_starts"] for c in t["cells"] if c["level"] != 0})
    lines = [f"# Study `{t['study']}`", "",
             f"{len(values)} value(s) x {len(t['seeds'])} learning seed(s) ({t['seeds'][0]} .. {t['seeds'][-1]}); "
             f"each final policy evaluated on {', '.join(map(str, n_starts)) or 'no'} test starts of seed "
             f"{t['test_seed']} per noise level (x the paper's start stds; level 0: the nominal start, n = 1).", "",
             "Values: " + "; ".join(f"{v['index']}: `{v['label']}`" for v in values) + ".", "",
             "## Held-out success of the learned coupling (%)", "",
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
    s = t["statistics"]
    lines += ["", "Statistics: IQM, the " + s["iqm"] + "; its interval, the " + s["iqm_ci95"] + ". P(improves): "
              + s["prob_improvement"] + ". Permutation p: " + s["permutation_p"] + "; Holm p: " + s["holm_p"] + ".",
              "", "Every number here is in `table.json`, computed from the rows of `rows.jsonl` by "
              "`mjx-ballcup report FOLDER`; `curves.png` and `robustness.png` are drawn from the same rows."]
    if invocations:
        lines += ["", "Commands that measured these rows (a rerun measures only the missing ones):", ""]
        lines += [f"- `{' '.join([os.path.basename(inv['command'][0])] + inv['command'][1:])}`"
                  for inv in invocations if inv.get("command")]
    return "\n".join(lines) + "\n"


def _curves(rows: list[dict], values: list[dict], seeds: list[int]) -> dict:
    out = {}
    for v in values:
        rr = [r for r in rows if r["kind"] == "curve" and r["phase"] == "b" and r["value"] == v["index"]]
        if not rr:
            continue
        its = sorted({r["iteration"] for r in rr})
        get = {(r["seed"], r["iteration"]): r for r in rr}
        if any((s, i) not in get for s in seeds for i in its):
            continue
        out[v["index"]] = {k: np.array([[get[(s, i)][k] for i in its] for s in seeds])
                           for k in ("trials", "mean_policy_success", "mean_policy_return")}
    return out


def plot_curves(t: dict, rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = _curves(rows, t["values"], t["seeds"])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for i, v in enumerate(t["values"]):
        c = curves.get(v["index"])
        if c is None:
            continue
        x = c["trials"][0]
        for a, key in zip(ax, ("mean_policy_success", "mean_policy_return"), strict=True):
            y = c[key]
            a.plot(x, np.median(y, 0), color=f"C{i}", label=f"{v['index']}: {v['label']}")
            a.fill_between(x, y.min(0), y.max(0), color=f"C{i}", alpha=0.2, lw=0)
    ax[0].set(xlabel="trials of phase (b) (rollouts)", ylabel="success of the mean policy (monitoring starts)",
              ylim=(-0.05, 1.05), title=f"median and range over {len(t['seeds'])} seed(s)")
    ax[1].set(xlabel="trials of phase (b) (rollouts)", ylabel="return of the mean policy", yscale="log")
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_robustness(t: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i, v in enumerate(t["values"]):
        cells = [c for c in t["cells"] if c["value"] == v["index"]]
        if not cells:
            continue
        x = [c["level"] for c in cells]
        y = np.array([100 * c["iqm"] for c in cells])
        lo = y - np.array([100 * c["iqm_ci95"][0] for c in cells])
        hi = np.array([100 * c["iqm_ci95"][1] for c in cells]) - y
        ax.errorbar(x, y, yerr=[lo, hi], color=f"C{i}", marker="o", ms=4, capsize=3,
                    label=f"{v['index']}: {v['label']} (IQM, 95 % CI)")
    shown = set()
    for r in t["reference"]:
        key = r["coupling"]
        rr = [q for q in t["reference"] if q["coupling"] == key and q["value"] == r["value"]]
        sig = tuple((q["level"], q["success_rate"]) for q in rr)
        if sig in shown:
            continue
        shown.add(sig)
        ax.plot([q["level"] for q in rr], [100 * q["success_rate"] for q in rr], ls="--" if key == "hand" else ":",
                color="0.4", label=f"{REFERENCE_NAMES.get(key, key)}, no learning (value {r['value']})")
    ax.set(xlabel="start noise (x the paper's stds)", ylabel="held-out success (%)", ylim=(-3, 103),
           title=f"test starts of seed {t['test_seed']}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(out: str, log=print) -> dict:
    """table.json, report.md, curves.png and robustness.png of the study in ``out``, from its store; returns the
    table. A StoreError when ``out`` holds no study."""
    study = runfolder.read_json(os.path.join(out, STUDY_FILE))
    if study is None:
        raise store_lib.StoreError(f"{out} holds no study ({STUDY_FILE} is missing)")
    rows = store_lib.Store.read(out).rows()
    t = table(study, rows)
    runfolder.write_json(os.path.join(out, "table.json"), t)
    invocations = (runfolder.read_json(os.path.join(out, "meta.json"), {}) or {}).get("invocations", [])
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write(markdown(t, invocations))
    plot_curves(t, rows, os.path.join(out, "curves.png"))
    plot_robustness(t, os.path.join(out, "robustness.png"))
    if log:
        log(f"wrote {', '.join(os.path.join(out, f) for f in FILES)}")
    return t
