"""A study's figures, drawn from its table and rows (:mod:`mjx_ballcup.report` writes them beside report.md):
``curves.png`` (learning curves, median and range over seeds), ``heldout.png`` (the held-out learning curve) and
``robustness.png`` (success against start noise, IQM with its 95 % interval, the reference couplings' Wilson bands).
"""

from __future__ import annotations

import numpy as np

from mjx_ballcup import seeds as seeds_lib

REFERENCE_NAMES = {"hand": "start PD (primitive.hand_*)", "tuned_pd": "tuned PD", "first_guess_pd": "first-guess PD",
                   "none": "no coupling"}
# each reference coupling's colour and line style in the robustness figure
REFERENCE_STYLES = {"none": ("0.55", ":"), "hand": ("0.3", "--"), "first_guess_pd": ("0.45", "-."),
                    "tuned_pd": ("0.1", "--")}


def complete(curve_rows: list[dict], seeds: list[int]) -> tuple[list, dict]:
    """(iterations, {(seed, iteration): row}) of one curve's rows; ([], {}) unless every seed has every iteration."""
    its = sorted({r["iteration"] for r in curve_rows})
    get = {(r["seed"], r["iteration"]): r for r in curve_rows}
    return ([], {}) if any((s, i) not in get for s in seeds for i in its) else (its, get)


def _curves(rows: list[dict], values: list[dict], seeds: list[int], phase: str = "b") -> dict:
    """{value: {metric: (seeds, iterations)}} of phase (b)'s curves; of phase (a)'s (per group, keyed by its first
    value) with ``phase`` 'a'."""
    out = {}
    for v in values:
        rr = [r for r in rows if r["kind"] == "curve" and r["phase"] == phase and (
            r["value"] == v["index"] if phase == "b" else (r.get("values") or [None])[0] == v["index"])]
        its, get = complete(rr, seeds)
        if not its:
            continue
        out[v["index"]] = {k: np.array([[get[(s, i)][k] for i in its] for s in seeds])
                           for k in ("trials", "mean_policy_success", "mean_policy_return")}
    return out


def plot_curves(t: dict, rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phase = "b" if any(r["kind"] == "curve" and r["phase"] == "b" for r in rows) else "a"
    curves = _curves(rows, t["values"], t["seeds"], phase)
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
    ax[0].set(xlabel=f"trials of phase ({phase}) (rollouts)", ylim=(-0.05, 1.05),
              ylabel="success of the mean policy (monitoring starts)" if phase == "b" else
              "nominal success of the mean policy", title=f"median and range over {len(t['seeds'])} seed(s)")
    ax[1].set(xlabel=f"trials of phase ({phase}) (rollouts)", ylabel="return of the mean policy (a gap: zero)")
    ax[1].set_yscale("log", nonpositive="mask")  # a zero return is a gap, not a cliff down to the float floor
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_heldout(t: dict, path: str) -> None:
    """Held-out success against trials (median and range over seeds), one panel per level, the reference
    couplings as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lvls = sorted({h["level"] for h in t["heldout"]})
    fig, axes = plt.subplots(1, len(lvls), figsize=(4.2 * len(lvls), 3.8), squeeze=False)
    for ax, lvl in zip(axes[0], lvls, strict=True):
        for i, v in enumerate(t["values"]):
            hh = sorted((h for h in t["heldout"] if h["value"] == v["index"] and h["level"] == lvl),
                        key=lambda h: h["trials"])
            if not hh:
                continue
            x = [h["trials"] for h in hh]
            ax.plot(x, [100 * h["median"] for h in hh], "o-", ms=3, color=f"C{i}", label=f"{v['index']}: {v['label']}")
            ax.fill_between(x, [100 * h["min"] for h in hh], [100 * h["max"] for h in hh], color=f"C{i}", alpha=0.15)
        for j, r in enumerate(dict(((r["coupling"], r["success_rate"]), r) for r in t["reference"]
                                   if r["level"] == lvl and r["coupling"] != "none").values()):
            ax.axhline(100 * r["success_rate"], color="0.3", ls=("--", ":", "-.")[j % 3], lw=1,
                       label=f"{REFERENCE_NAMES.get(r['coupling'], r['coupling'])}, no learning")
        ax.set(xscale="log", xlabel="trials of phase (b) (rollouts)", ylabel="held-out success (%)", ylim=(-3, 103),
               title=f"noise x{lvl:g}, median and range of {len(t['seeds'])} seeds")
    axes[0][0].legend(fontsize=8)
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
        style = REFERENCE_STYLES.get(key, ("0.4", ":"))
        lx = [q["level"] for q in rr]
        ax.plot(lx, [100 * q["success_rate"] for q in rr], color=style[0], ls=style[1],
                label=f"{REFERENCE_NAMES.get(key, key)}, no learning (value {r['value']}; 95 % Wilson)")
        band = [q for q in rr if "ci95" in q and q.get("n_starts", 2) > 1]  # not the nominal start's one rollout
        if band:
            ax.fill_between([q["level"] for q in band], [100 * q["ci95"][0] for q in band],
                            [100 * q["ci95"][1] for q in band], color=style[0], alpha=0.15, lw=0)
    ax.set(xlabel="start noise (x the paper's stds)", ylabel="held-out success (%)", ylim=(-3, 103),
           title=f"{seeds_lib.role(t['test_seed'])} starts of seed {t['test_seed']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
