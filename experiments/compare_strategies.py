"""PoWER against the other policy-search methods on the same compiled Ball-in-a-Cup phase (b), equal budgets.

Every method learns the perceptual coupling (kappa, delta: 198 gains; w frozen) from the main job's start (phase
(a)'s shipped policy results/reproduce/policy_a_hand.npz with the tuned PD coupling of mjx_ballcup.config), at the
main job's training noise, with the same samples x starts per iteration and the same number of iterations, so
the same number of trials; each behind the same Strategy interface in the same compiled iteration, all the seeds
of a run as one vmapped program:

  tune    each method's main hyper-parameter over a grid (METHODS), --tune-seeds seeds per value (seeds 0, 1, ...),
          measured on VALIDATION starts (seed 1000003) at --dev-levels; the value with the best median mean success
          is kept. The grid's values are traced numbers: one compiled program per method serves the whole grid.
          A best value at an edge of the values tried gets the next one beyond it (one grid ratio), up to
          --extend-edges times; the test stage runs again for a method whose choice moved
  test    the chosen value, --seeds seeds (100, 101, ...: never a tuning run), on TEST starts of a fresh seed
          (--test-seed), --test-num per level, with the tuned PD coupling (the start) on the same starts as the
          reference; medians and ranges over seeds, Wilson intervals per seed
  report  comparison.md and learning_curves.png (per method against trials, on the training starts at the
          training noise: the median over seeds of each iteration's samples' success, and the mean policy's
          success pooled over seeds; the tuned PD's test success at that noise as a line)

The physics is --backend's (default auto: C MuJoCo on the CPU; meta.json records it and a folder of another physics
is refused). Every learning program is a run folder under --out (config.json, meta.json, status.json,
phase_b/metrics.csv with measured seconds per iteration, policies); a rerun skips finished programs and stages
whose output exists.
Tiny sizes for a smoke test:
  python experiments/compare_strategies.py --out /tmp/cs --quick
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

from mjx_ballcup.cli import positive_int  # noqa: E402  (no jax: light modules)
from mjx_ballcup.physics import CHOICES, DEFAULT  # noqa: E402

VALIDATION_SEED = 1_000_003
TEST_SEED = 20_261_217  # fresh: the robustness study's test seeds were 20261214 and 20261216
BASE_POLICY = "results/reproduce/policy_a_hand.npz"
TEST_SEED_OFFSET = 100  # learning seeds of the test stage: 100, 101, ... (tuning used 0, 1, ...)

# method -> (fixed settings of its Config, the main hyper-parameter, its grid). "sigma_scale" multiplies the main
# job's exploration std (0, 300, 15) (w, kappa, delta); the others are Config fields, sigma at 1x. Each grid is
# centred on the pilot's choice (results/compare_pilot/, validation starts: five methods chose an edge of its
# grid (0.5, 1, 2), (0.03, 0.1, 0.3) or (5, 20, 80) there) with a factor of 2 (4 for RWR's beta) on either side;
# a choice at an edge is extended: the tune stage tries the grid's next value beyond it (the grid's ratio, once more
# per --extend-edges) until the choice lies inside the values tried; one still at an edge is flagged in the report.
METHODS = {
    "power": (dict(buffer_size=10, reuse_history=False), "sigma_scale", (0.5, 1.0, 2.0)),
    "cem": (dict(elite_fraction=0.1), "sigma_scale", (0.25, 0.5, 1.0)),
    "cmaes": ({}, "sigma_scale", (0.5, 1.0, 2.0)),
    "snes": ({}, "sigma_scale", (0.25, 0.5, 1.0)),
    "pibb": (dict(eliteness=10.0), "sigma_scale", (0.25, 0.5, 1.0)),
    "reinforce": (dict(optimizer="adam", utility="rank"), "learning_rate", (0.01, 0.03, 0.1)),
    "enac": (dict(optimizer="adam", utility="rank", ridge=0.1), "learning_rate", (0.01, 0.03, 0.1)),
    "rwr": (dict(utility="return"), "beta", (20.0, 80.0, 320.0)),
}


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/compare")
    p.add_argument("--stages", nargs="+", choices=("tune", "test", "report"), default=["tune", "test", "report"])
    p.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--base-policy", default=BASE_POLICY)
    p.add_argument("--iterations", type=positive_int, default=None, help="default: the main job's phase (b)")
    p.add_argument("--samples", type=positive_int, default=None, help="samples per iteration (default: the main job's)")
    p.add_argument("--conditions", type=positive_int, default=None, help="starts per sample (default: the main job's)")
    p.add_argument("--tune-seeds", type=positive_int, default=2)
    p.add_argument("--extend-edges", type=int, default=2, help="values tried beyond a grid's edge while the choice "
                   "lies at an edge of those tried (per method; 0: the grid only)")
    p.add_argument("--seeds", type=positive_int, default=10)
    p.add_argument("--dev-num", type=positive_int, default=200)
    p.add_argument("--dev-levels", type=float, nargs="+", default=[3.0, 4.0, 5.0])
    p.add_argument("--test-seed", type=int, default=TEST_SEED)
    p.add_argument("--test-num", type=positive_int, default=1000)
    p.add_argument("--test-levels", type=float, nargs="+", default=[1.0, 2.0, 3.0, 4.0, 5.0])
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    if args.extend_edges < 0:
        p.error(f"--extend-edges must be >= 0, got {args.extend_edges}")
    if any(not v >= 0 for v in args.dev_levels + args.test_levels):
        p.error("noise levels must be >= 0")
    if args.quick:
        args.iterations, args.samples, args.conditions = 1, 2, 2
        args.tune_seeds, args.seeds, args.dev_num, args.test_num = 1, 2, 4, 4
        args.dev_levels, args.test_levels = [3.0], [3.0]
    return args


def beyond_edge(scores: dict, grid) -> float | None:
    """The next value to try for a method whose tried values (value -> validation score) have their best at an edge:
    one grid step (the geometric grid's ratio) beyond that edge, or None when the best lies inside the values tried
    (the first value tried wins a tie, as in the choice)."""
    tried = sorted(scores)
    best = max(scores, key=lambda v: (scores[v], -list(scores).index(v)))
    if len(tried) < 2 or tried[0] < best < tried[-1]:
        return None
    ratio = grid[1] / grid[0]
    return float(best * ratio) if best == tried[-1] else float(best / ratio)


def phase_config(base_cfg, method: str, value: float, args, seeds: int):
    from mjx_ballcup import experiment, strategies

    ref = base_cfg.phase_b
    settings, hp, _ = METHODS[method]
    sigma = tuple(float(s) for s in ref.strategy.sigma)
    kw = dict(settings)
    if hp == "sigma_scale":
        sigma = tuple(value * s for s in sigma)
    else:
        kw[hp] = value
    phase = dataclasses.replace(ref, iterations=args.iterations or ref.iterations, samples=args.samples or ref.samples,
                                conditions=args.conditions or ref.conditions,
                                strategy=strategies.config_class(method)(sigma=sigma, **kw))
    phase = dataclasses.replace(phase, chunk_size=experiment.chunk_for(
        phase.samples * phase.conditions + phase.conditions, seeds))
    return phase


def main(argv=None):
    args = parse(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import coupling, experiment, physics

    out = args.out
    os.makedirs(out, exist_ok=True)
    backend = physics.resolve(args.backend)
    experiment.record_invocation(out, args.stages, physics=backend, args=vars(args), methods={
        k: dict(settings=v[0], hp=v[1], grid=v[2]) for k, v in METHODS.items()})
    say = lambda msg: print(msg, flush=True)  # noqa: E731
    base_cfg = config_lib.override(config_lib.default_config(), {"task.backend": backend})
    env = experiment.load_env(base_cfg)
    coupled, params_a, _ = experiment.load_policy(args.base_policy)
    prim = params_a.primitive
    start = coupling.hand_tuned(coupled, prim, params_a.weights.w, **experiment.hand_gains(base_cfg))  # tuned PD
    tuned_pd = coupling.PolicyParams(start, prim)

    def learn(tag, method, value, seeds):
        """All seeds as one vmapped program; the test stage's seeds start at TEST_SEED_OFFSET, so none of its runs
        repeats a tuning run."""
        first = TEST_SEED_OFFSET if tag == "test" else 0
        cfg = dataclasses.replace(base_cfg, seeds=seeds, seed=first,
                                  phase_b=phase_config(base_cfg, method, value, args, seeds))
        return experiment.run_program(os.path.join(out, tag, method, f"{value:g}"), cfg, "b", env, coupled, start,
                                      prim,
                                      log=lambda msg: say(f"{tag} {method} {METHODS[method][1]}={value:g}: {msg}"))

    def success(params_list, levels, num, seed):
        return experiment.success_by_level(env, coupled, base_cfg.rollout, params_list, levels, num, seed,
                                           backend=backend)

    table = experiment.seed_table

    # ------------------------------------------------------------------------------------------------- tune
    tune_path = os.path.join(out, "tune.json")
    tune = experiment.read_json(tune_path, {}) or {}

    def tune_one(method, value, extension=False):
        key = f"{method}/{value:g}"
        if key in tune:
            return
        _, hp, _ = METHODS[method]
        res = learn("tune", method, value, args.tune_seeds)
        t = table(success(res.all_params, args.dev_levels, args.dev_num, VALIDATION_SEED))
        score = float(np.median([np.mean([t[lvl]["per_seed"][i] for lvl in args.dev_levels])
                                 for i in range(args.tune_seeds)]))
        tune[key] = dict(method=method, hp=hp, value=value, validation=t, score=score, extension=extension,
                         trials=res.info["trials"], seeds=args.tune_seeds, wall_s=res.info["wall_s"],
                         compile_s=res.info["compile_s"])
        experiment.write_json(tune_path, tune)
        say(f"{method} {hp}={value:g}{' (beyond the grid)' if extension else ''}: validation " + ", ".join(
            f"{k:g}x {100 * v['median']:.1f} %" for k, v in t.items()) + f" (score {100 * score:.1f})")

    def scores(method):
        return {v["value"]: v["score"] for v in tune.values() if v["method"] == method}

    if "tune" in args.stages:
        for method in args.methods:
            grid = METHODS[method][2]
            for value in grid:
                tune_one(method, value)
            for _ in range(args.extend_edges):
                value = beyond_edge(scores(method), grid)
                if value is None:
                    break
                tune_one(method, value, extension=True)

    def chosen(method):
        cands = [v for v in tune.values() if v["method"] == method]
        if not cands:
            raise SystemExit(f"{tune_path} has no tuning result for {method}: run the tune stage first")
        return max(cands, key=lambda v: v["score"])  # the first of the grid on ties

    # ------------------------------------------------------------------------------------------------- test
    test_path = os.path.join(out, "test.json")
    test = experiment.read_json(test_path, {}) or {}
    if "test" in args.stages:
        if "tuned_pd" not in test:
            test["tuned_pd"] = dict(table=table(success([tuned_pd], args.test_levels, args.test_num, args.test_seed)))
            experiment.write_json(test_path, test)
        for method in args.methods:
            best = chosen(method)
            if method in test and test[method]["value"] == best["value"]:
                continue
            if method in test:
                say(f"{method}: the choice moved from {test[method]['value']:g} to {best['value']:g} (grid extended):"
                    " testing it again")
            t0 = time.perf_counter()
            res = learn("test", method, best["value"], args.seeds)
            learn_s = time.perf_counter() - t0
            rows = success(res.all_params, args.test_levels, args.test_num, args.test_seed)
            test[method] = dict(hp=best["hp"], value=best["value"], table=table(rows), rows=rows,
                                trials=res.info["trials"], seeds=args.seeds, wall_s=res.info["wall_s"],
                                compile_s=res.info["compile_s"], learn_s=learn_s,
                                seconds=time.perf_counter() - t0, seed=args.test_seed, num=args.test_num)
            experiment.write_json(test_path, test)
            say(f"{method} (test, {best['hp']}={best['value']:g}): " + ", ".join(
                f"{k:g}x {100 * v['median']:.1f} %" for k, v in test[method]["table"].items()))

    if "report" in args.stages:
        report(out, args, tune, test, base_cfg.phase_b.noise_scale)
    return 0


def report(out, args, tune, test, train_noise: float):
    """comparison.md and learning_curves.png from tune.json, test.json and the test runs' metrics.csv."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in METHODS if m in test]

    def by_level(tbl):  # a table by noise level: float keys, whether it was read back from JSON ("4.0") or not
        return {float(k): v for k, v in tbl.items()}
    from mjx_ballcup import experiment

    meta = experiment.read_json(os.path.join(out, "meta.json"), {}) or {}
    lines = ["# Policy-search methods on Ball-in-a-Cup phase (b), equal budgets", "",
             f"Machine: {meta.get('processor', '?')}, {meta.get('cpu_count', '?')} cores, "
             f"{len(meta.get('devices', []))} XLA host devices; jax {meta.get('jax', '?')}; physics "
             f"{meta.get('physics', 'mjx (not recorded)')}. Commands, in order (meta.json):", ""]
    lines += [f"    {' '.join(inv.get('command') or [])}" for inv in meta.get("invocations", [])] + [""]
    if methods:
        levels = list(by_level(test[methods[0]]["table"]))
        first = test[methods[0]]
        nseeds = first.get("seeds", len(np.atleast_1d(first["wall_s"])))
        lines += [f"Test starts of seed {first['seed']}, {first['num']} per level; median (min, max) over {nseeds} "
                  f"seeds; {first['trials']} trials per seed; hyper-parameter chosen on validation starts (tune.json);"
                  " a choice at an edge of its grid was extended beyond it (--extend-edges); one still at an edge"
                  " of the values tried may be short of its best. "
                  "Learning s: the measured wall-clock of the learning iterations (compile excluded), per seed "
                  "(the seeds ran as one program: its time / seeds); the methods ran one after another with the same "
                  "rollouts, so a drift of the machine's speed shows in this column: a method's own update cost is "
                  "benchmarks/strategy_update.py's.", "",
                  "| method | chosen | " + " | ".join(f"{float(lvl):g}x" for lvl in levels)
                  + " | learning s per seed |",
                  "|---|---|" + "---|" * len(levels) + "---|"]
        pd = by_level(test.get("tuned_pd", {}).get("table", {}))
        lines.append("| tuned PD (start) | - | " + " | ".join(
            f"{100 * pd[lvl]['median']:.1f}" if lvl in pd else "-" for lvl in levels) + " | - |")
        for m in methods:
            t = by_level(test[m]["table"])
            cells = [f"{100 * t[lvl]['median']:.1f} ({100 * t[lvl]['min']:.1f}, {100 * t[lvl]['max']:.1f})"
                     for lvl in levels]
            tried = [v["value"] for v in tune.values() if v["method"] == m] or list(METHODS[m][2])
            edge = " (edge of the values tried)" if test[m]["value"] in (min(tried), max(tried)) else ""
            per_seed = np.sum(test[m]["wall_s"]) / test[m].get("seeds", len(np.atleast_1d(test[m]["wall_s"])))
            lines.append(f"| {m} | {test[m]['hp']} {test[m]['value']:g}{edge} | " + " | ".join(cells)
                         + f" | {per_seed:.0f} |")
    if tune:
        lines += ["", "Validation (tune.json): median over seeds of the mean success at "
                  + ", ".join(f"{lvl:g}x" for lvl in args.dev_levels), "",
                  "| method | hp | value | score % |", "|---|---|---|---|"]
        for v in tune.values():
            beyond = " (beyond the grid)" if v.get("extension") else ""
            lines.append(f"| {v['method']} | {v['hp']} | {v['value']:g}{beyond} | {100 * v['score']:.1f} |")
    with open(os.path.join(out, "comparison.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    fig, (ax, ax_m) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for m in methods:
        path = os.path.join(out, "test", m, f"{test[m]['value']:g}", "phase_b", "metrics.csv")
        if os.path.exists(path):
            with open(path) as fh:
                rows = list(csv.DictReader(fh))
            samples, mean_pol = {}, {}
            for r in rows:  # one row per iteration and seed (a seed column with seeds > 1)
                samples.setdefault(int(r["trials"]), []).append(float(r["success_rate"]))
                mean_pol.setdefault(int(r["trials"]), []).append(float(r["mean_policy_success"]))
            x = sorted(samples)
            line, = ax.plot(x, [100 * np.median(samples[t]) for t in x], label=m)
            ax_m.plot(x, [100 * np.mean(mean_pol[t]) for t in x], label=m, color=line.get_color())
    pd = by_level(test.get("tuned_pd", {}).get("table", {}))
    for a in (ax, ax_m):
        if train_noise in pd:
            a.axhline(100 * pd[train_noise]["median"], color="k", ls="--", lw=1,
                      label=f"tuned PD ({train_noise:g}x test)")
        a.set_xlabel("trials")
    ax.set_ylabel("success (%)")
    ax.set_title("the iteration's samples (exploring), median over seeds", fontsize=10)
    ax_m.set_title("the mean policy on the iteration's starts, pooled over seeds", fontsize=10)
    ax_m.legend(fontsize=8)
    fig.suptitle(f"Phase (b) at the training noise ({train_noise:g}x)")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "learning_curves.png"), dpi=120)
    plt.close(fig)
    print(f"wrote {out}/comparison.md and learning_curves.png", flush=True)


if __name__ == "__main__":
    sys.exit(main())
