"""A study of a step-based learner (Brax's PPO) on the step-wise environment, beside the episodic learners.

Each run trains PPO (:func:`mjx_ballcup.rl.train_ppo`) with one named setting and one seed on the main job's task, and
at ``num_evals`` points (the first before any update) scores its deterministic policy on held-out starts at each
level (:func:`mjx_ballcup.rl.success_rows`: the starts the evaluator runs a coupling on). Every score is a row of the
study's store (:mod:`mjx_ballcup.store`; key: setting, seed, env steps, level, the starts' seed, their number), with
the training's wall-clock up to that point (its own evaluations left out). A rerun skips the runs whose last point is
stored (a killed run starts again). The reference couplings (the tuned PD and the shipped learned coupling, no
learning) are scored on the same starts once; the learned coupling's row carries the control steps the main job
learned it with (:func:`power_steps`).

``report.md``, ``table.json`` and ``curves.png`` (success against env steps, log axis, median and range over seeds,
the references as lines) are generated from the store alone (:func:`write_report`).
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from mjx_ballcup import provenance, runfolder, seeds, stats
from mjx_ballcup import store as store_lib

KEY_FIELDS = ("setting", "seed", "steps", "level", "starts_seed", "num")
REFERENCES = ("tuned_pd", "learned")


def power_steps(cfg) -> int:
    """Control steps of the episodic learning of ``cfg`` (phase (a) and phase (b), every rollout of every iteration)."""
    def phase(p):
        return p.iterations * (p.samples * p.conditions + p.eval_conditions)

    return (phase(cfg.phase_a) + phase(cfg.phase_b)) * cfg.rollout.horizon


def run(out: str, *, settings: dict, seeds, steps: int, levels, num: int, starts_seed: int, num_evals: int,
        env_settings: dict | None = None, cfg=None, log=print, command=None) -> dict:
    """Every setting x seed into the store in ``out`` (see the module docstring); returns the report's table."""
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import evaluation, rl, stepenv

    cfg = config_lib.default_config() if cfg is None else cfg
    env_settings = dict(env_settings or {})
    fixed = dict(steps=int(steps), levels=[float(x) for x in levels], num=int(num), starts_seed=int(starts_seed),
                 num_evals=int(num_evals), env=env_settings, settings=settings, task=config_lib.to_dict(cfg)["task"],
                 power_steps=power_steps(cfg))
    st = store_lib.Store.open(out, KEY_FIELDS, fixed)
    provenance.write_meta(out, command, study="rl")
    levels = [float(x) for x in levels]

    def scored(setting, seed, step, wall, rows):
        return [dict(setting=setting, seed=seed, steps=int(step), wall_s=float(wall), level=r["noise_scale"],
                     starts_seed=int(starts_seed), num=int(num), successes=r["successes"],
                     success_rate=r["success_rate"], mean_return=r["mean_return"], diverged=r["diverged"])
                for r in rows]

    if not st.rows(setting="learned"):  # the references, no learning
        for name in REFERENCES:
            rows = evaluation.evaluate("robust_learned", noise_scales=levels, num=num, seed=starts_seed,
                                       couplings=(name,), log=None, task=cfg.task)
            st.add(scored(name, -1, power_steps(cfg) if name == "learned" else 0, 0.0, rows))
    env = stepenv.make_env(cfg, **env_settings)
    for setting, ppo in settings.items():
        for seed in seeds:
            done = [r for r in st.rows(setting=setting, seed=int(seed)) if r["steps"] >= steps]
            if done:
                log(f"{setting} seed {seed}: stored")
                continue
            clock = dict(start=time.perf_counter(), evaluating=0.0)

            def on_params(step, make_policy, params, setting=setting, seed=seed, clock=clock):
                t0 = time.perf_counter()
                wall = t0 - clock["start"] - clock["evaluating"]
                rows = rl.success_rows(cfg, rl.brax_policy(make_policy, params), levels, num, starts_seed,
                                       name=setting, log=None, **env_settings)
                st.add(scored(setting, int(seed), step, wall, rows))
                clock["evaluating"] += time.perf_counter() - t0
                log(f"{setting} seed {seed}: {step:,} env steps, {wall:.0f} s: "
                    + ", ".join(f"x{r['noise_scale']:g} {100 * r['success_rate']:.1f} %" for r in rows))

            rl.train_ppo(env, num_timesteps=int(steps), seed=int(seed), num_evals=int(num_evals), run_evals=False,
                         policy_params_fn=on_params, **ppo)
    return write_report(out, log=log)


def table(out: str) -> dict:
    """The report's numbers from the store: per setting, level and env-steps point the seeds' success (median, min,
    max, IQM with its bootstrap interval); the references' rows as they are."""
    st = store_lib.Store.read(out)
    rows, fixed = st.rows(), st.fixed
    curves = {}
    for setting in dict.fromkeys(r["setting"] for r in rows if r["setting"] not in REFERENCES):
        rr = [r for r in rows if r["setting"] == setting]
        seeds = sorted({r["seed"] for r in rr})
        for level in fixed["levels"]:
            pts = []
            for step in sorted({r["steps"] for r in rr if r["level"] == level}):
                got = {r["seed"]: r for r in rr if r["level"] == level and r["steps"] == step}
                if set(got) != set(seeds):
                    continue
                x = [100 * got[s]["success_rate"] for s in seeds]
                pts.append(dict(steps=step, wall_s=float(np.median([got[s]["wall_s"] for s in seeds])),
                                **stats.median_min_max(x), iqm=stats.iqm(x), iqm_ci95=list(stats.bootstrap_ci(x))))
            curves.setdefault(setting, {})[str(level)] = dict(seeds=seeds, points=pts)
    refs = {r["setting"]: {} for r in rows if r["setting"] in REFERENCES}
    for r in rows:
        if r["setting"] in REFERENCES:
            lo, hi = stats.wilson_interval(r["successes"], r["num"])
            refs[r["setting"]][str(r["level"])] = dict(success=100 * r["success_rate"], ci95=[100 * lo, 100 * hi],
                                                       steps=r["steps"])
    return dict(fixed=fixed, curves=curves, references=refs)


def is_rl_study(out: str) -> bool:
    """Whether ``out`` holds a store of this kind of study (its key fields say so)."""
    head = store_lib.head(out) or {}
    return list(head.get("key_fields") or []) == list(KEY_FIELDS)


def write_report(out: str, log=print, figures: bool = True) -> dict:
    """``table.json``, ``report.md`` and (``figures``) ``curves.png`` in ``out`` from its store."""
    t = table(out)
    runfolder.write_json(os.path.join(out, "table.json"), t)
    f = t["fixed"]
    role = seeds.role(f["starts_seed"])
    lines = ["# PPO (Brax) on the step-wise environment against the episodic learners", "",
             f"{f['num']} {role} starts of seed {f['starts_seed']} per level; budget {f['steps']:,} env (control) "
             f"steps per run ({f['steps'] / f['power_steps']:.1f}x the {f['power_steps']:,} the main job's PoWER "
             f"learns with); environment {json.dumps(f['env'])}. Success in %: PPO as the median (min, max) over its "
             "seeds at its last point; the references (no learning) with their 95 % Wilson intervals.", ""]
    levels = [str(x) for x in f["levels"]]
    lines += ["| | " + " | ".join(f"x{float(x):g}" for x in levels) + " |", "|---" * (len(levels) + 1) + "|"]
    for name, ref in t["references"].items():
        lines.append(f"| {name} | " + " | ".join(
            f"{ref[x]['success']:.1f} [{ref[x]['ci95'][0]:.1f}, {ref[x]['ci95'][1]:.1f}]" if x in ref else "-"
            for x in levels) + " |")
    for name, by_level in t["curves"].items():
        cells = []
        for x in levels:
            pts = by_level.get(x, {}).get("points", [])
            cells.append(f"{pts[-1]['median']:.1f} ({pts[-1]['min']:.1f}, {pts[-1]['max']:.1f}) at "
                         f"{pts[-1]['steps']:,}" if pts else "-")
        n = len(next(iter(by_level.values()))["seeds"]) if by_level else 0
        lines.append(f"| PPO {name} ({n} seeds) | " + " | ".join(cells) + " |")
    lines += ["", "![success against env steps](curves.png)", "",
              "Generated from this folder's `rows.jsonl` by `python experiments/ppo.py report --out FOLDER`; the runs: "
              "`meta.json`."]
    runfolder.write_text(os.path.join(out, "report.md"), "\n".join(lines) + "\n")
    if figures:
        plot(t, os.path.join(out, "curves.png"))
    if log:
        log(f"wrote {out}/report.md")
    return t


def plot(t: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = [str(x) for x in t["fixed"]["levels"]]
    fig, axes = plt.subplots(1, len(levels), figsize=(3.2 * len(levels), 3.2), sharey=True, squeeze=False)
    for ax, x in zip(axes[0], levels, strict=True):
        for name, by_level in t["curves"].items():
            pts = [p for p in by_level.get(x, {}).get("points", []) if p["steps"] > 0]  # (a log axis: no step 0)
            if not pts:
                continue
            s = [p["steps"] for p in pts]
            ax.plot(s, [p["median"] for p in pts], label=f"PPO {name}")
            ax.fill_between(s, [p["min"] for p in pts], [p["max"] for p in pts], alpha=0.2)
        for name, ref in t["references"].items():
            if x in ref:
                ax.axhline(ref[x]["success"], color="0.2" if name == "tuned_pd" else "C3", ls="--" if name ==
                           "tuned_pd" else ":", label=name)
                if name == "learned":
                    ax.plot([ref[x]["steps"]], [ref[x]["success"]], "o", color="C3")
        ax.set_xscale("log")
        ax.set_title(f"start noise x{float(x):g}")
        ax.set_xlabel("env (control) steps")
    axes[0][0].set_ylabel("held-out success %")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
