"""A policy under task conditions: held-out success of one policy and its reference couplings for each of named
conditions (task settings: the perception's, the model's, the reward's), no learning, in a study store, its report
generated from the rows.

``conditions.run(out, policy="robust_learned", conditions={"ideal": {}, "latency 20 ms": {"task.latency": 0.02}},
couplings=("tuned_pd", "learned"), levels=(4.0, 5.0), num=1000, seed=seeds.TEST_SEED)``

- every row is keyed by (condition, coupling, start-noise level, test seed, number of starts) and records the
  condition's settings; a rerun measures only what is missing (a condition, a level or a coupling more), refuses a
  condition name given other settings, another policy, horizon or physics, and resumes after a kill;
- every row of one condition is one compiled evaluator (the perception's numbers are traced: one program serves
  every perceived condition), on the same test starts (``seed``) for every condition and coupling;
- ``out/table.json`` and ``out/report.md`` (per condition and level each coupling's success with its 95 % Wilson
  interval) and ``out/conditions.png`` (success against each setting varied alone, per coupling and level) are
  generated from the rows (:func:`write`; ``mjx-ballcup report OUT``).
"""

from __future__ import annotations

import hashlib
import os
import shlex

import numpy as np

from mjx_ballcup import config as config_lib
from mjx_ballcup import evaluation, policyfile, provenance, runfolder, seeds
from mjx_ballcup import perception as perception_lib
from mjx_ballcup import physics as physics_lib
from mjx_ballcup import store as store_lib

KEY_FIELDS = ("study", "condition", "coupling", "level", "test_seed", "num")
KIND = "conditions"

# named conditions (dotted task changes): each perception and model factor alone at several strengths, and together
PRESET = {f"task.{k}": v for k, v in config_lib.REALISTIC.items()}  # the realistic preset's task settings
REALISTIC = {k: v for k, v in PRESET.items() if k.split(".")[1] in perception_lib.SETTINGS}  # its perception
MODEL = {k: v for k, v in PRESET.items() if k not in REALISTIC}  # its uncertain model
NAMED = {"simulator": {}} | {
    f"latency {ms} ms": {"task.latency": ms / 1000} for ms in (0, 2, 5, 10, 20, 30, 40, 60)} | {
    f"noise {mm} mm": {"task.ball_noise": mm / 1000} for mm in (1, 2, 5, 10, 20)} | {
    f"camera {hz} Hz": {"task.camera_rate": float(hz)} for hz in (100, 60, 30)} | {
    f"drop {pc} %": {"task.frame_drop": pc / 100} for pc in (2, 10, 30)} | {
    "realistic": REALISTIC} | {
    f"string {mm} mm": {"task.string_length_std": mm / 1000} for mm in (2, 5, 10)} | {
    f"ball mass {pc} %": {"task.ball_mass_std": pc / 100} for pc in (5, 10, 20)} | {
    f"damping {pc} %": {"task.damping_std": pc / 100} for pc in (10, 20, 30)} | {
    f"torque noise {pc} %": {"task.torque_noise": pc / 100} for pc in (1, 2, 5)} | {
    f"friction {pc} %": {"task.friction_std": pc / 100} for pc in (1, 2, 5)} | {
    f"cup radius {mm} mm": {"task.cup_radius_std": mm / 1000} for mm in (1, 2)} | {
    "model": MODEL, "realistic preset": PRESET}


def slug(name: str) -> str:
    """A condition's name as a folder name: ``latency 20 ms`` -> ``latency_20_ms``, ``drop 2 %`` -> ``drop_2_pc``."""
    out = "".join(c if c.isalnum() else "_" for c in name.replace("%", "pc")).strip("_")
    return "_".join(p for p in out.split("_") if p)


def task_config(changes: dict, control_dt: float, backend: str) -> config_lib.Config:
    """The configuration of a condition: dotted ``task.*`` changes (not the physics) on the task, checked as a
    learn's, at ``control_dt`` on ``backend`` (its ``.task``, ``perception_params()``, ``model_params()``)."""
    bad = [k for k in changes if not k.startswith("task.") or k == "task.backend"]
    if bad:
        raise config_lib.ConfigError(f"a condition changes task settings only (not the physics), got {bad}")
    base = config_lib.Config(rollout=config_lib.RolloutConfig(control_dt=control_dt))
    return config_lib.override(base, {"task.backend": backend} | dict(changes))


def definition(name: str, policy: str, horizon: int, backend: str) -> dict:
    """What every row shares (the store's fixed settings): the policy (by name and content), horizon, physics."""
    path = policyfile.resolve(policy)
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:16]
    return dict(kind=KIND, study=name, policy=policy if path != policy else os.path.basename(policy),
                sha256=digest, horizon=int(horizon), backend=backend)


def run(out: str, *, policy: str, conditions: dict, couplings=("tuned_pd", "learned"), levels=(1.0, 2.0, 4.0),
        num: int = 1000, seed: int = seeds.TEST_SEED, horizon: int = 200, backend: str = physics_lib.DEFAULT,
        name: str = "conditions", log=print, command: list[str] | None = None) -> dict:
    """Measure what ``out``'s store lacks (see the module docstring); returns the table."""
    backend = physics_lib.resolve(backend)
    if not conditions:
        raise config_lib.ConfigError("give at least one condition")
    bad = [c for c in couplings if c not in config_lib.COUPLINGS]
    if bad or not couplings:
        raise config_lib.ConfigError(f"couplings must be among {', '.join(config_lib.COUPLINGS)}, "
                                     f"got {list(couplings)}")
    levels = [float(x) for x in levels]
    if not levels or any(not x >= 0 for x in levels) or num < 1:
        raise config_lib.ConfigError(f"give levels >= 0 and num >= 1, got levels {levels}, num {num}")
    coupled = policyfile.load_policy(policyfile.resolve(policy))[0]
    tasks = {c: task_config(ch, coupled.control_dt, backend).task for c, ch in conditions.items()}  # checked first
    fixed = definition(name, policy, horizon, backend)
    with runfolder.folder_lock(out):
        store = store_lib.Store.open(out, KEY_FIELDS, fixed)
        held = {r["condition"]: r["changes"] for r in store.rows()}
        for cond, changes in conditions.items():
            if cond in held and held[cond] != _plain(changes):
                raise store_lib.StoreError(f"{out} holds condition {cond!r} with the changes {held[cond]}; this run "
                                           f"gives it {_plain(changes)}: name it otherwise")
        provenance.record_invocation(out, ["conditions"], physics=backend, command=command)
        for cond, changes in conditions.items():
            have = store.keys()
            for c in couplings:
                todo = [lv for lv in levels if store.missing([dict(study=name, condition=cond, coupling=c, level=lv,
                                                                   test_seed=seed, num=num)], have)]
                if not todo:
                    continue
                if log:
                    log(f"condition {cond!r} ({_describe(changes)}), {c}: levels {todo}")
                rows = evaluation.evaluate(policyfile.resolve(policy), noise_scales=todo, num=num, seed=seed,
                                           couplings=(c,), horizon=horizon, backend=backend, task=tasks[cond],
                                           log=log and (lambda m: log("  " + m.strip())))
                store.add([dict(study=name, condition=cond, coupling=c, level=float(r["noise_scale"]),
                                test_seed=seed, num=num, changes=_plain(changes), successes=r["successes"],
                                success_rate=r["success_rate"], ci95=r["ci95"], mean_return=r["mean_return"],
                                diverged=r["diverged"]) for r in rows])
        return write(out, log=log)


def _plain(changes: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in changes.items()}


def _describe(changes: dict) -> str:
    return ", ".join(f"{k.split('.', 1)[1]} {v}" for k, v in changes.items()) or "as the task is"


def is_conditions(out: str) -> bool:
    head = store_lib.head(out) or {}
    return (head.get("fixed") or {}).get("kind") == KIND


def _ordered(conds: list[dict]) -> list[dict]:
    """Conditions grouped by the settings they change (groups in the order first measured), within a group of one
    numeric setting by its value (a condition added later lands beside its kind)."""
    groups: list = []
    for c in conds:
        g = tuple(sorted(c["changes"]))
        if g not in groups:
            groups.append(g)

    def key(ic):
        i, c = ic
        vals = list(c["changes"].values())
        numeric = len(vals) == 1 and isinstance(vals[0], (int, float)) and not isinstance(vals[0], bool)
        return (groups.index(tuple(sorted(c["changes"]))), float(vals[0]) if numeric else 0.0, i)

    return [c for _, c in sorted(enumerate(conds), key=key)]


def table(fixed: dict, rows: list[dict]) -> dict:
    """The numbers of the report, from the rows alone."""
    conds, couplings, levels = [], [], sorted({r["level"] for r in rows})
    for r in rows:
        if r["condition"] not in [c["name"] for c in conds]:
            conds.append(dict(name=r["condition"], changes=r["changes"]))
        if r["coupling"] not in couplings:
            couplings.append(r["coupling"])
    conds = _ordered(conds)
    cells = [dict(condition=r["condition"], coupling=r["coupling"], level=r["level"], n=r["num"],
                  successes=r["successes"], success_rate=r["success_rate"], ci95=r["ci95"], diverged=r["diverged"])
             for r in sorted(rows, key=lambda r: ([c["name"] for c in conds].index(r["condition"]),
                                                  couplings.index(r["coupling"]), r["level"]))]
    return dict(study=fixed["study"], policy=fixed["policy"], sha256=fixed["sha256"], backend=fixed["backend"],
                horizon=fixed["horizon"], test_seeds=sorted({r["test_seed"] for r in rows}), conditions=conds,
                couplings=couplings, levels=levels, cells=cells)


def markdown(t: dict, invocations: list) -> str:
    get = {(c["condition"], c["coupling"], c["level"]): c for c in t["cells"]}
    cols = [(c, lv) for lv in t["levels"] for c in t["couplings"]]
    lines = [f"# Study `{t['study']}`: a policy under task conditions", "",
             f"Policy `{t['policy']}` (sha256 {t['sha256']}), physics {t['backend']}, {t['horizon']} control steps; "
             f"test starts of seed {', '.join(map(str, t['test_seeds']))}, the same for every condition and "
             "coupling. Success in % of the starts, [95 % Wilson interval]; the start noise as a multiple of the "
             "paper's training stds.", "",
             "| condition | settings | " + " | ".join(f"{c} x{lv:g}" for c, lv in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for cond in t["conditions"]:
        cells = []
        for c, lv in cols:
            x = get.get((cond["name"], c, lv))
            cells.append("" if x is None else f"{100 * x['success_rate']:.1f} [{100 * x['ci95'][0]:.1f}, "
                         f"{100 * x['ci95'][1]:.1f}]")
        lines.append(f"| {cond['name']} | {_describe(cond['changes'])} | " + " | ".join(cells) + " |")
    n = sorted({c["n"] for c in t["cells"]})
    lines += ["", f"{', '.join(map(str, n))} starts per cell. Every number here is in `table.json`, computed from the "
              "rows of `rows.jsonl` by `mjx-ballcup report FOLDER`; `conditions.png` is drawn from the same rows.", "",
              "Commands that measured these rows (a rerun measures only the missing ones):", ""]
    lines += [f"- `{shlex.join(i['command'])}`" for i in invocations if i.get("command")]  # quoted as typed
    return "\n".join(lines) + "\n"


def _alone(t: dict) -> dict:
    """{setting: [(value, condition name)]} of the settings that conditions vary alone (the condition without
    changes, where there is one, at the setting's ideal end)."""
    out: dict = {}
    for cond in t["conditions"]:
        if len(cond["changes"]) == 1:
            (k, v), = cond["changes"].items()
            if isinstance(v, (int, float)):
                out.setdefault(k, []).append((float(v), cond["name"]))
    return {k: sorted(v) for k, v in out.items() if len(v) >= 2}


def plot(t: dict, path: str) -> bool:
    """Success against each setting varied alone (a panel each, four a row), per coupling (colour; not the uncoupled
    one: the report has its rows) at the lowest, the middle and the highest level (style); False where no setting is
    varied alone."""
    alone = _alone(t)
    if not alone:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    get = {(c["condition"], c["coupling"], c["level"]): c for c in t["cells"]}
    lvs = t["levels"]
    shown = sorted({lvs[0], lvs[len(lvs) // 2], lvs[-1]})
    ncol = min(4, len(alone))  # four panels a row
    nrow = -(-len(alone) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol + 1.6, 3.4 * nrow), squeeze=False)
    for ax in axes.flat[len(alone):]:
        ax.set_visible(False)
    for ax, (setting, pts) in zip(list(axes.flat)[:len(alone)], alone.items(), strict=True):
        for i, c in enumerate(t["couplings"]):
            if c == "none":
                continue
            for j, lv in enumerate(shown):
                xy = [(x, get[(n, c, lv)]) for x, n in pts if (n, c, lv) in get]
                if not xy:
                    continue
                x = np.array([p[0] for p in xy])
                y = np.array([100 * p[1]["success_rate"] for p in xy])
                # the interval holds the rate; rounding can put a bound a hair inside it
                lo = np.maximum(y - np.array([100 * p[1]["ci95"][0] for p in xy]), 0.0)
                hi = np.maximum(np.array([100 * p[1]["ci95"][1] for p in xy]) - y, 0.0)
                ax.errorbar(x, y, yerr=[lo, hi], color=f"C{i}", ls=["-", "--", ":", "-."][j % 4], marker="o", ms=3,
                            capsize=2, label=f"{c} x{lv:g}")
        ax.set_xlabel(setting.split(".", 1)[1])
        ax.set_ylabel("success (%)")
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
    axes[0][ncol - 1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle(f"{t['policy']} under task conditions, x the paper's start noise (95 % Wilson intervals)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write(out: str, log=print, figures: bool = True) -> dict:
    """table.json, report.md and conditions.png of the study in ``out``, from its store."""
    st = store_lib.Store.read(out)
    t = table(st.fixed, st.rows())
    runfolder.write_json(os.path.join(out, "table.json"), t)
    invocations = (runfolder.read_json(os.path.join(out, "meta.json"), {}) or {}).get("invocations", [])
    runfolder.write_text(os.path.join(out, "report.md"), markdown(t, invocations))
    drawn = figures and plot(t, os.path.join(out, "conditions.png"))
    if log:
        log(f"wrote {out}/table.json, {out}/report.md" + (f", {out}/conditions.png" if drawn else ""))
    return t


__all__ = ["run", "write", "table", "is_conditions", "KEY_FIELDS"]
