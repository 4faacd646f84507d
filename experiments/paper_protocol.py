"""The paper's protocol on this task, 10 seeds: phase (a) from two demonstrations, phase (b) until the tuned PD.

Stages (each writes its JSON; a rerun skips what is done, the learning programs are run folders under --out):
  a       phase (a) in the paper's protocol (1 rollout per iteration, importance sampling over the best 10 of the
          history, sigma_w 5; the main job's phase (a)) from each demonstration, --seeds seeds as one vmapped
          program: the shipped near miss (data/demonstration.npz) and a clear miss (data/demonstration_far.npz, made
          by `experiments/make_demonstration.py --miss-range 0.15 0.25`). Per seed: trials to the first nominal
          success and to consistent success (the mean policy's nominal rollout succeeds at every later iteration);
          the paper: 60-80 trials.
  b       phase (b) in the paper's protocol (4 rollouts per iteration on one start drawn at 1x, importance sampling
          over the best 10 of the history) from phase (a)'s policy of the robustness study (--base-policy), one
          program of --seeds seeds per variant, extended on resume to each of --points iterations and evaluated
          there on --num validation starts at 1x; at the last point also at 2x and 3x. The tuned PD on the same
          starts is the reference: a seed matches it once its 1x success is inside the PD's 95 % Wilson interval.
          The paper: converges after 600-800 trials.
  report  report.md and curves.png from a.json and b.json.

The physics is the configured one (--backend, default auto: C MuJoCo on the CPU); every rate here, the tuned PD's
included, is measured on it. Tiny sizes for a smoke test:
  python experiments/paper_protocol.py --out runs/pp --quick
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

from mjx_ballcup import seeds  # noqa: E402  (imports nothing)
from mjx_ballcup.cli import positive_int  # noqa: E402  (no jax: light modules)
from mjx_ballcup.physics import CHOICES, DEFAULT  # noqa: E402

VALIDATION_SEED = seeds.VALIDATION_SEED  # the robustness study's validation starts (experiments/robust.py)
BASE_POLICY = "reproduce_a_hand"  # shipped (mjx_ballcup/data/policies/): phase (a)'s policy, ybar refitted (as experiments/robust.py)
TUNED_PD_POLICY = "robust_tuned_pd"  # shipped
DEMOS = ("near", "far")
FAR_DEMO = "demonstration_far.npz"
STAGES = ("a", "b", "report")
# phase (b) variants: (name, what, start, sigma (w, kappa, delta)); all in the paper's protocol at 1x
VARIANTS = [
    ("paper", "the paper preset: from the first-guess PD (kp 20, kd 4), w learned too, sigma (2, 20, 4)", "default",
     (2.0, 20.0, 4.0)),
    ("sigma_300", "coupling only, from the first-guess PD, sigma (0, 300, 15) (the robust recipe's std)", "default",
     (0.0, 300.0, 15.0)),
    ("zero_300", "coupling only, from zero coupling, sigma (0, 300, 15)", "zero", (0.0, 300.0, 15.0)),
]


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/paper_protocol")
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--seeds", type=positive_int, default=10)
    p.add_argument("--iterations-a", type=positive_int, default=150, help="phase (a): 1 trial per iteration")
    p.add_argument("--demos", nargs="+", choices=DEMOS, default=list(DEMOS))
    p.add_argument("--base-policy", default=BASE_POLICY)
    p.add_argument("--tuned-pd", default=TUNED_PD_POLICY)
    p.add_argument("--variants", nargs="+", choices=[v[0] for v in VARIANTS], default=[v[0] for v in VARIANTS])
    p.add_argument("--points", type=positive_int, nargs="+", default=[25, 50, 100, 200, 500],
                   help="phase (b) iterations (4 trials each) at which the mean policy is evaluated")
    p.add_argument("--num", type=positive_int, default=200, help="validation starts per level, seed and point")
    p.add_argument("--final-levels", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    if args.quick:
        args.seeds, args.iterations_a, args.points, args.num = 2, 3, [1, 2], 4
        args.variants, args.final_levels = args.variants[:1], [1.0, 2.0]
    return args


def _number(x) -> float | None:
    return None if np.isnan(x) else float(x)


def main(argv=None):
    args = parse(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    from mjx_ballcup import build, coupling, evaluation, phase_run, physics, policyfile, provenance, runfolder, stats
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import demonstration as demo_lib
    from mjx_ballcup.strategies import power

    out = args.out
    os.makedirs(out, exist_ok=True)
    backend = physics.resolve(args.backend)
    provenance.record_invocation(out, args.stages, args=vars(args), physics=backend)
    say = lambda m: print(m, flush=True)  # noqa: E731
    base = config_lib.override(config_lib.default_config(), {"task.backend": backend})
    env = build.load_env(base)

    # ------------------------------------------------------------------------------ phase (a), two demonstrations
    a_path = os.path.join(out, "a.json")
    if "a" in args.stages:
        done = runfolder.read_json(a_path, {}) or {}
        for demo in args.demos:
            if demo in done:
                continue
            path = None if demo == "near" else os.path.join(os.path.dirname(demo_lib.__file__), "data", FAR_DEMO)
            cfg = dataclasses.replace(config_lib.override(base, {"task.demonstration": path}), seeds=args.seeds,
                                      phase_a=dataclasses.replace(base.phase_a, iterations=args.iterations_a))
            coupled = build.coupled_config(cfg)
            data = demo_lib.load(path)
            weights, prim = build.imitate(coupled, data)
            traj0, sig0 = build.nominal_rollout(env, coupled, coupling.PolicyParams(weights, prim),
                                                     backend=backend)
            miss0 = _number(demo_lib.rim_miss(env, traj0.cup_pos, traj0.ball_pos, traj0.cup_rot))
            teacher = _number(demo_lib.rim_miss(env, data.cup, data.ball))
            say(f"demonstration {demo}: the teacher's ball {teacher} m from the cup at the rim; imitated through the "
                f"arm: ball in cup {bool(sig0.success)}, {miss0} m from it")
            res = phase_run.run_in_folder(os.path.join(out, f"a_{demo}"), cfg, "a", env, coupled, weights, prim,
                                         log=lambda m, d=demo: say(f"a_{d}: {m}"))
            succ = np.asarray(res.metrics["mean_policy_success"]).reshape(args.iterations_a, -1).T  # (seeds, its)
            per = [stats.first_and_consistent(r) for r in succ]
            wall = np.asarray(res.metrics["wall_s"]).reshape(args.iterations_a, -1)[:, 0]
            done[demo] = dict(demonstration=f"mjx_ballcup/data/{FAR_DEMO}" if path else "shipped", teacher_miss_m=teacher,
                              imitation_success=bool(sig0.success), imitation_miss_m=miss0,
                              iterations=args.iterations_a, trials_per_iteration=cfg.phase_a.trials_per_iteration,
                              first=[f for f, _ in per], consistent=[c for _, c in per],
                              final_success=succ[:, -1].tolist(), wall_s=float(wall.sum()),
                              compile_s=res.info.get("compile_s"))
            runfolder.write_json(a_path, done)
            say(f"phase (a) from the {demo} demonstration: trials to the first nominal success {done[demo]['first']}, "
                f"to consistent success {done[demo]['consistent']}")

    # ---------------------------------------------------------------------------- phase (b) to the tuned PD
    b_path = os.path.join(out, "b.json")
    if "b" in args.stages:
        done = runfolder.read_json(b_path, {}) or {}
        coupled, params_a, _ = policyfile.load_policy(args.base_policy)
        _, tuned, _ = policyfile.load_policy(args.tuned_pd)
        prim, w_a = params_a.primitive, params_a.weights.w
        levels = sorted(set([1.0] + list(args.final_levels)))

        def success(params_list, lvls):
            rows = evaluation.success_by_level(env, coupled, base.rollout, params_list, lvls, args.num,
                                               VALIDATION_SEED, backend=backend)
            return rows

        if "tuned_pd" not in done:
            done["tuned_pd"] = success([coupling.PolicyParams(tuned.weights, prim)], levels)
            runfolder.write_json(b_path, done)
        points = sorted(set(args.points))
        default_gains = build.hand_gains(config_lib.Config())  # kp 20, kd 4
        for name, what, start, sigma in VARIANTS:
            if name not in args.variants:
                continue
            w0 = (coupling.hand_tuned(coupled, prim, w_a, **default_gains) if start == "default"
                  else coupling.zero_coupling(coupled, w_a))
            phase = dataclasses.replace(config_lib.paper_config().phase_b, eval_conditions=0,
                                        strategy=power.Config(sigma=sigma, reuse_history=True))
            folder = os.path.join(out, f"b_{name}")
            entry = done.setdefault(name, dict(what=what, start=start, sigma=list(sigma), points={}))
            for n_it in points:
                if str(n_it) in entry["points"]:
                    continue
                cfg = dataclasses.replace(base, seeds=args.seeds, phase_b=dataclasses.replace(
                    phase, iterations=n_it, chunk_size=phase_run.chunk_for(phase.samples + 1, args.seeds)))
                t0 = time.perf_counter()
                res = phase_run.extend_in_folder(folder, cfg, env, coupled, w0, prim, checkpoint_every=points[-1],
                                                log=lambda m, n=name: say(f"b_{n}: {m}"), variant=name, what=what,
                                                points=points)
                learn_s = time.perf_counter() - t0
                lv = levels if n_it == points[-1] else [1.0]
                rows = success(res.all_params, lv)
                entry["points"][str(n_it)] = dict(iterations=n_it, trials=n_it * phase.trials_per_iteration,
                                                  learn_s=learn_s, rows=rows)
                runfolder.write_json(b_path, done)
                say(f"b_{name} at {n_it} iterations ({n_it * phase.trials_per_iteration} trials): 1x validation "
                    f"success per seed " + ", ".join(f"{100 * r['success_rate']:.0f}" for r in rows
                                                     if r["noise_scale"] == 1.0) + " %")
    if "report" in args.stages:
        report(out)
    return 0


def report(out):
    import matplotlib

    from mjx_ballcup import runfolder
    from mjx_ballcup.paper import TRIALS_PHASE_A, TRIALS_PHASE_B

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = runfolder.read_json(os.path.join(out, "a.json"), {}) or {}
    b = runfolder.read_json(os.path.join(out, "b.json"), {}) or {}
    meta = runfolder.read_json(os.path.join(out, "meta.json"), {}) or {}
    lines = ["# The paper's protocol on this task", "",
             f"Command: `python experiments/paper_protocol.py --out {out}` (machine, versions and every invocation "
             "in meta.json).", ""]

    def med(v):
        got = [x for x in v if x is not None]
        return (f"{np.median(got):g}" if len(got) == len(v) else
                f"{np.median(got):g} of the {len(got)} that got there" if got else "none")

    if a:
        lines += ["## Phase (a): trials to nominal success (paper: " + TRIALS_PHASE_A + ")", "",
                  "| demonstration | teacher | imitation through the arm | trials to the first success (median; per "
                  "seed) | trials to consistent success (median; per seed) | seeds successful at the end |",
                  "|---|---|---|---|---|---|"]
        for demo, r in a.items():
            miss = "n/a" if r["imitation_miss_m"] is None else f"{100 * r['imitation_miss_m']:.1f} cm"
            tm = "n/a" if r["teacher_miss_m"] is None else f"ball {100 * r['teacher_miss_m']:.1f} cm from the cup"
            lines.append(f"| {demo} ({os.path.basename(r['demonstration'])}) | {tm} | "
                         f"{'in' if r['imitation_success'] else 'miss'}, ball "
                         f"{miss} from the cup at the rim | {med(r['first'])}; {r['first']} | "
                         f"{med(r['consistent'])}; {r['consistent']} | {int(sum(r['final_success']))} of "
                         f"{len(r['final_success'])} |")
        lines += ["", f"Budget {next(iter(a.values()))['iterations']} trials per seed; consistent: the mean "
                  "policy's nominal rollout succeeds at that iteration and every later one.", ""]
    if b:
        pd = {r["noise_scale"]: r for r in b["tuned_pd"]}
        lo = pd[1.0]["ci95"][0]
        lines += [f"## Phase (b): trials until the tuned PD at 1x (paper: converges after {TRIALS_PHASE_B})", "",
                  f"Validation starts (seed {VALIDATION_SEED}), {pd[1.0]['n']} per level and seed. Tuned PD: "
                  + ", ".join(f"{lv:g}x {100 * r['success_rate']:.1f} %" for lv, r in sorted(pd.items()))
                  + f"; a seed matches it at 1x once its success is >= {100 * lo:.1f} % (the PD's 95 % Wilson "
                  "interval).", "",
                  "| variant | trials | 1x median (min, max) | seeds matching the PD |", "|---|---|---|---|"]
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        for k, (name, v) in enumerate((n, v) for n, v in b.items() if n != "tuned_pd"):
            pts = sorted(v["points"].values(), key=lambda p: p["iterations"])
            x, meds, lows, highs = [], [], [], []
            for p in pts:
                s1 = [r["success_rate"] for r in p["rows"] if r["noise_scale"] == 1.0]
                x.append(p["trials"])
                meds.append(100 * np.median(s1))
                lows.append(100 * min(s1))
                highs.append(100 * max(s1))
                lines.append(f"| {name} | {p['trials']} | {100 * np.median(s1):.1f} ({100 * min(s1):.1f}, "
                             f"{100 * max(s1):.1f}) | {sum(s >= lo for s in s1)} of {len(s1)} |")
            first = []
            nseeds = len([r for r in pts[0]["rows"] if r["noise_scale"] == 1.0])
            for s in range(nseeds):
                hit = [p["trials"] for p in pts if [r for r in p["rows"] if r["noise_scale"] == 1.0][s]
                       ["success_rate"] >= lo]
                first.append(hit[0] if hit else None)
            v["first_match"] = first
            ax.plot(x, meds, "o-", color=f"C{k}", label=f"{name} (median and range of {nseeds} seeds)")
            ax.fill_between(x, lows, highs, color=f"C{k}", alpha=0.12)
        lines += ["", "Trials to the first evaluation point at which a seed matches the tuned PD at 1x (None: not "
                  "within the budget): " + "; ".join(f"{n} {v['first_match']} (median {med(v['first_match'])})"
                                                      for n, v in b.items() if n != "tuned_pd") + ".", ""]
        last = {n: max(v["points"].values(), key=lambda p: p["iterations"]) for n, v in b.items() if n != "tuned_pd"}
        lvls = sorted({r["noise_scale"] for p in last.values() for r in p["rows"]})
        lines += ["At the last point (median of the seeds (min, max)):", "",
                  "| variant | trials | " + " | ".join(f"{lv:g}x" for lv in lvls) + " |",
                  "|---|---|" + "---|" * len(lvls),
                  "| tuned PD | 0 | " + " | ".join(f"{100 * pd[lv]['success_rate']:.1f}" if lv in pd else ""
                                                   for lv in lvls) + " |"]
        for n, p in last.items():
            cells = []
            for lv in lvls:
                s = [r["success_rate"] for r in p["rows"] if r["noise_scale"] == lv]
                cells.append(f"{100 * np.median(s):.1f} ({100 * min(s):.1f}, {100 * max(s):.1f})" if s else "")
            lines.append(f"| {n} | {p['trials']} | " + " | ".join(cells) + " |")
        lines += ["", "Variants: " + "; ".join(f"{n}: {v['what']}" for n, v in b.items() if n != "tuned_pd") + ".", ""]
        ax.axhline(100 * pd[1.0]["success_rate"], color="k", ls="--", lw=1, label="tuned PD")
        ax.set(xscale="log", xlabel="trials per seed", ylabel="1x validation success (%)", ylim=(0, 101.5),
               title="phase (b), the paper's protocol")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(out, "curves.png"), dpi=120)
        plt.close(fig)
    if meta.get("processor"):
        lines += [f"Machine: {meta['processor']}, {meta.get('cpu_count')} cores; physics: "
                  f"{dict(c='C MuJoCo', mjx='MJX').get(meta.get('physics'), meta.get('physics'))}.", ""]
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
