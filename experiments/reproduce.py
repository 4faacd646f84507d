"""Reproduce the paper's evaluation in one command: both phases, both protocols, seeds, robustness, figures.

  1. imitation of the shipped demonstration (91 kernels);
  2. phase (a), PoWER on w at the nominal start, --seeds seeds, each protocol ONE compiled program
     (a vmap over seeds, split over the host devices, lax.scan over iterations):
       paper    1 rollout per iteration, importance sampling over the best 10 of the history;
       batched  --samples-a-batched rollouts per iteration, this iteration's rollouts only;
  3. phase (b) from seed 0's paper-protocol phase-(a) policy (plus, beyond the paper, --robust-seeds seeds
     of the batched protocol trained at --robust-noise x the stds): ybar refitted to its nominal rollout, the
     coupling started at the hand-tuned gains, PoWER on (w, kappa, delta) under the paper's training
     perturbations (0.01 m, 0.1 m/s), --seeds seeds per protocol:
       paper    --samples-b-paper rollouts per iteration from one perturbed start each, importance
                sampling over the history; the mean policy is monitored on --monitor-b fresh starts
                per iteration (not counted as trials, not used for learning);
       batched  --samples-b x --conditions-b rollouts per iteration, this iteration's rollouts only;
  4. held-out evaluation (seed --eval-seed, never used in training): no / hand-tuned / learned coupling on
     --eval-num starts at each noise scale of --sweep, 95 % Wilson intervals; the learned policy of the
     sweep is the batched-protocol seed with the best mean-policy training success over its last 5
     iterations (a choice made on training data only); every seed's learned policy at x1 and x2 on
     --per-seed-num starts;
  5. figures and tables: learning curves (return log-log, success linear, against trials and against
     wall-clock), Fig. 5 trajectories, success against noise scale, a table against the paper;
  6. the video (experiments/render_video.py in a subprocess; skipped cleanly without OpenGL).

Every learning program is a run folder of its own under --out (a_paper/, a_batched/, b_paper/, b_batched/,
b_robust/: config.json, meta.json, status.json, phase_x/metrics.csv, policies), run by
mjx_ballcup.phase_run.run_phase; a rerun with the same --out skips the programs that finished and says so.
Seed s of every program draws from the key of `mjx-ballcup learn --seed s` for its phase.
Writes into --out: meta.json, phase_a.csv, phase_b.csv (protocol, seed, iteration, trials, wall_s, metrics),
eval.json, per_seed.json, summary.json, report.md, learning_curves_a.png, learning_curves_b.png,
trajectories.png/.npz, robustness.png, policy_a_hand.npz (phase b's start), policy_b_best.npz,
policy_b_robust.npz, catch.gif, catch_strip.png, catch.json.
Tiny sizes for a smoke test:
  python experiments/reproduce.py --out runs/r --seeds 2 --iterations-a 2 --iterations-a-batched 1 \\
      --samples-a-batched 2 --iterations-b 1 --samples-b 2 --conditions-b 2 --iterations-b-paper 1 \\
      --samples-b-paper 2 --monitor-b 2 --robust-seeds 0 --eval-num 4 --per-seed-num 4 --sweep 0 2 --no-video
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import subprocess
import sys
import time

from mjx_ballcup.paper import TRIALS_PHASE_A, TRIALS_PHASE_B  # noqa: E402  (no jax: light module)
from mjx_ballcup.seeds import VALIDATION_SEED  # noqa: E402  (imports nothing)

PAPER = dict(
    trials_a=TRIALS_PHASE_A,
    trials_b=TRIALS_PHASE_B,
    success_x1="not reported as a rate (robust)",
    success_x2="not reported as a rate",
)


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--seeds", type=int, default=10, help="independent seeds per phase and protocol")
    p.add_argument("--iterations-a", type=int, default=40, help="phase a, paper protocol (1 rollout each)")
    p.add_argument("--sigma-w-a", type=float, default=5.0)
    p.add_argument("--iterations-a-batched", type=int, default=10)
    p.add_argument("--samples-a-batched", type=int, default=16)
    p.add_argument("--iterations-b", type=int, default=40, help="phase b, batched protocol")
    p.add_argument("--samples-b", type=int, default=7)
    p.add_argument("--conditions-b", type=int, default=8)
    p.add_argument("--iterations-b-paper", type=int, default=100)
    p.add_argument("--samples-b-paper", type=int, default=4)
    p.add_argument("--monitor-b", type=int, default=8, help="paper protocol: fresh starts for the mean policy")
    p.add_argument("--sigma-w-b", type=float, default=2.0)
    p.add_argument("--sigma-kappa", type=float, default=20.0)
    p.add_argument("--sigma-delta", type=float, default=4.0)
    p.add_argument(
        "--robust-seeds",
        type=int,
        default=4,
        help="beyond the paper: also train the batched phase (b) at --robust-noise x the training stds "
        "with this many seeds (0: skip), evaluated as 'learned_robust'",
    )
    p.add_argument("--robust-noise", type=float, default=2.0)
    p.add_argument("--time-varying", action="store_true", help="PoWER's time-varying update in every run")
    p.add_argument("--eval-num", type=int, default=1000)
    p.add_argument("--per-seed-num", type=int, default=200)
    p.add_argument("--sweep", type=float, nargs="+", default=[0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
    p.add_argument("--eval-seed", type=int, default=VALIDATION_SEED)  # the seed its results used
    p.add_argument("--no-video", action="store_true")
    args = p.parse_args(argv)
    for k, v in vars(args).items():
        if isinstance(v, int) and not isinstance(v, bool) and k not in ("eval_seed", "robust_seeds") and v < 1:
            p.error(f"--{k.replace('_', '-')} must be >= 1")
        if isinstance(v, float) and not v >= 0:
            p.error(f"--{k.replace('_', '-')} must be >= 0")
    if args.robust_seeds < 0:
        p.error("--robust-seeds must be >= 0")
    if any(not s >= 0 for s in args.sweep):
        p.error("--sweep noise scales must be >= 0")
    return args


def main(argv=None):
    args = parse(argv)
    import mjx_ballcup

    mjx_ballcup.setup_host_devices()

    import jax
    import numpy as np

    from mjx_ballcup import build, coupling, evaluation, phase_run, physics, policyfile, provenance, runfolder
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import demonstration as demo_lib
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib
    from mjx_ballcup.strategies import power

    os.makedirs(args.out, exist_ok=True)
    provenance.write_meta(args.out, args=vars(args))
    t_all = time.perf_counter()
    ndev = len(jax.devices())
    # the fields' own defaults (first-guess PD gains, phase (b) at 1x) on the physics of the shipped results
    base = config_lib.override(config_lib.Config(), {"task.backend": physics.SHIPPED})
    backend = base.task.backend
    env = build.load_env(base)
    coupled = build.coupled_config(base)
    weights, prim = build.imitate(coupled, demo_lib.load())
    _, sig0 = build.nominal_rollout(env, coupled, coupling.PolicyParams(weights, prim), backend=backend)
    print(f"imitation: nominal attempt ball in cup {bool(sig0.success)}, return {float(sig0.ret):.3g}", flush=True)
    timings = {}

    chunk = phase_run.chunk_for

    def program(name, phase_name, phase_cfg, seeds, weights_, prim_):
        """One learning program (all seeds as one vmapped program) in its own run folder; skipped if finished."""
        cfg = dataclasses.replace(base, seeds=seeds, **{f"phase_{phase_name}": phase_cfg})
        res = phase_run.run_in_folder(os.path.join(args.out, name), cfg, phase_name, env, coupled, weights_, prim_,
                                     log=lambda m: print(f"{name}: {m}", flush=True))
        m = {k: np.asarray(v).reshape(np.shape(v)[0], -1).T for k, v in res.metrics.items()}  # (seeds, iterations)
        timings[name] = dict(compile_s=res.info.get("compile_s", 0.0), run_s=float(m["wall_s"][0].sum()),
                             rollouts=seeds * phase_cfg.iterations * (phase_cfg.samples * phase_cfg.conditions
                                                                      + (phase_cfg.eval_conditions or
                                                                         phase_cfg.conditions)),
                             seeds=seeds, iterations=phase_cfg.iterations)
        return res, m

    rows_csv = {"a": [], "b": []}
    fields = None

    def record(phase, protocol, m, per_iter):
        nonlocal fields
        fields = [k for k in m if k != "wall_s"]
        seeds, iters = m["mean_return"].shape
        wall = np.cumsum(m["wall_s"][0])  # measured, per iteration (all seeds together)
        for s_ in range(seeds):
            for i in range(iters):
                rows_csv[phase].append([protocol, s_, i + 1, (i + 1) * per_iter, float(wall[i])]
                                       + [float(m[k][s_, i]) for k in fields])

    runs = {}
    # ---- phase (a), both protocols
    for protocol, s_, iters, reuse in (("paper", 1, args.iterations_a, True),
                                       ("batched", args.samples_a_batched, args.iterations_a_batched, False)):
        ph = config_lib.PhaseConfig(iterations=iters, samples=s_, chunk_size=chunk(s_ + 1, args.seeds),
                                    strategy=power.Config(sigma=(args.sigma_w_a, 0.0, 0.0), reuse_history=reuse,
                                                          time_varying=args.time_varying))
        res, m = program(f"a_{protocol}", "a", ph, args.seeds, weights, prim)
        record("a", protocol, m, s_)
        succ = m["mean_policy_success"]  # (seeds, iterations), the deterministic nominal rollout
        first = [int(np.argmax(r >= 1)) + 1 if np.any(r >= 1) else None for r in succ]
        stays = [bool(np.all(r[f - 1:] >= 1)) if f else False for r, f in zip(succ, first)]
        trials = [None if f is None else f * s_ for f in first]
        runs[f"a_{protocol}"] = dict(res=res, metrics=m, per_iter=s_, trials_to_success=trials, stays=stays)
        print(f"phase (a) {protocol}: trials to the first nominal success per seed {trials}; successful ever "
              f"after {stays}", flush=True)

    # ---- phase (b) from seed 0's paper-protocol phase-(a) policy
    params_a = runs["a_paper"]["res"].all_params[0]
    traj_a, sig_a = build.nominal_rollout(env, coupled, params_a, backend=backend)
    prim_b = build.refit_ybar(coupled, prim, traj_a)
    w_hand = build.coupling_variant(coupled, prim_b, params_a.weights, "hand", **build.hand_gains(base))
    sig_b = (args.sigma_w_b, args.sigma_kappa, args.sigma_delta)
    jobs = [("paper", args.samples_b_paper, 1, args.iterations_b_paper, True, args.monitor_b, args.seeds, 1.0),
            ("batched", args.samples_b, args.conditions_b, args.iterations_b, False, 0, args.seeds, 1.0)]
    if args.robust_seeds:
        jobs.append(("robust", args.samples_b, args.conditions_b, args.iterations_b, False, 0, args.robust_seeds,
                     args.robust_noise))
    for protocol, s_, c, iters, reuse, mon, seeds, noise in jobs:
        ph = config_lib.PhaseConfig(iterations=iters, samples=s_, conditions=c, eval_conditions=mon, noise_scale=noise,
                                    chunk_size=chunk(s_ * c + (mon or c), seeds),
                                    strategy=power.Config(sigma=sig_b, reuse_history=reuse,
                                                          time_varying=args.time_varying))
        res, m = program(f"b_{protocol}", "b", ph, seeds, w_hand, prim_b)
        record("b", protocol, m, s_ * c)
        runs[f"b_{protocol}"] = dict(res=res, metrics=m, per_iter=s_ * c)
    for phase in ("a", "b"):
        with open(os.path.join(args.out, f"phase_{phase}.csv"), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["protocol", "seed", "iteration", "trials", "wall_s"] + fields)
            w.writerows(rows_csv[phase])

    # ---- held-out evaluation
    t0 = time.perf_counter()
    n_pad = args.eval_num + (-args.eval_num) % ndev
    evaluate = evaluation.make_evaluator(env, coupled, sharding=rollout_lib.sharding_for(n_pad), backend=backend)

    def success(weights_, scale, n):
        params = {"x": coupling.PolicyParams(weights_, prim_b)}
        ev = evaluate if n + (-n) % ndev == n_pad else evaluation.make_evaluator(
            env, coupled, sharding=rollout_lib.sharding_for(n + (-n) % ndev), backend=backend)
        r = evaluation.success_rows(ev, params, [scale], n, args.eval_seed, log=None)[0]
        return {k: v for k, v in r.items() if k not in ("coupling", "noise_scale")}

    def learned(run, s_):
        return runs[run]["res"].all_params[s_].weights

    def select(run, filename, **meta):
        """The run's seed with the best mean-policy training success over its last 5 iterations, saved."""
        tail = runs[run]["metrics"]["mean_policy_success"][:, -5:].mean(1)
        seed = int(np.argmax(tail))
        w = learned(run, seed)
        policyfile.save_policy(os.path.join(args.out, filename), coupled, coupling.PolicyParams(w, prim_b),
                               dict(phase="b", seed=seed, selected_by="training success, last 5 iterations", **meta))
        return seed, w

    best, w_best = select("b_batched", "policy_b_best.npz", protocol="batched")
    variants = [("none", build.coupling_variant(coupled, prim_b, params_a.weights, "none")), ("hand", w_hand),
                ("learned", w_best)]
    robust_seed = None
    if args.robust_seeds:
        robust_seed, w_robust = select("b_robust", "policy_b_robust.npz", protocol="batched",
                                       train_noise=args.robust_noise)
        variants.append(("learned_robust", w_robust))
    rows = []
    for name, w_ in variants:
        for scale in args.sweep:
            r = dict(coupling=name, noise_scale=scale, **success(w_, scale, args.eval_num))
            rows.append(r)
            print(f"  {name:8s} x{scale:<4g}: success {100 * r['success_rate']:5.1f} % "
                  f"[{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}]", flush=True)
    per_seed = []
    for run in ("b_batched", "b_paper"):
        for s_ in range(args.seeds):
            w_ = learned(run, s_)
            for scale in (1.0, 2.0):
                per_seed.append(dict(protocol=run[2:], seed=s_, noise_scale=scale,
                                     **success(w_, scale, args.per_seed_num)))
    timings["evaluation"] = dict(run_s=time.perf_counter() - t0)
    runfolder.write_json(os.path.join(args.out, "eval.json"), dict(eval_seed=args.eval_seed, learned_seed=best,
                                                                    rows=rows))
    runfolder.write_json(os.path.join(args.out, "per_seed.json"), dict(eval_seed=args.eval_seed, rows=per_seed))

    # ---- Fig. 5: one perturbed start at x1, the first held-out one on which the uncoupled primitive misses and
    # the learned coupling catches (the rule is fixed here; the rates above say how typical that is)
    def ro(params_, d0_):  # the same compiled single rollout as the nominal ones above
        return build.nominal_rollout(env, coupled, params_, data0=d0_, backend=backend)

    task1 = env_lib.noise(1.0)
    keys = jax.random.split(jax.random.key(args.eval_seed), 64)
    pick, first_miss, trajs = None, None, {}
    for i in range(len(keys)):
        d0 = env_lib.reset(keys[i], env, task1)
        _, s_none = ro(coupling.PolicyParams(variants[0][1], prim_b), d0)
        if bool(s_none.success):
            continue
        first_miss = i if first_miss is None else first_miss
        _, s_learned = ro(coupling.PolicyParams(w_best, prim_b), d0)
        if bool(s_learned.success):
            pick = i
            break
    rule = "uncoupled misses, learned catches"
    if pick is None:
        pick, rule = (first_miss or 0), "uncoupled misses (no start of the first 64 where learned catches)"
    d0 = env_lib.reset(keys[pick], env, task1)
    for name, w_ in variants:
        tr, sg = ro(coupling.PolicyParams(w_, prim_b), d0)
        trajs[name] = (jax.device_get(tr), bool(sg.success))
    np.savez(os.path.join(args.out, "trajectories.npz"), start_index=pick,
             **{f"{n}_{k}": np.asarray(getattr(t, k)) for n, (t, _) in trajs.items()
                for k in ("time", "cup_pos", "ball_pos")})
    plot_trajectories(args.out, trajs, pick)
    policyfile.save_policy(os.path.join(args.out, "policy_a_hand.npz"), coupled, coupling.PolicyParams(w_hand, prim_b),
                           dict(phase="a", seed=0, coupling="hand-tuned: the start of phase (b)"))

    hand1 = next(r for r in rows if r["coupling"] == "hand" and r["noise_scale"] == 1.0) if 1.0 in args.sweep else None
    summary = dict(
        imitation_nominal_success=bool(sig0.success),
        phase_a_policy_nominal_success=bool(sig_a.success),
        phase_a={p: dict(trials_to_first_success=runs[f"a_{p}"]["trials_to_success"],
                         successful_ever_after=runs[f"a_{p}"]["stays"]) for p in ("paper", "batched")},
        phase_b={p: dict(trials=int(runs[f"b_{p}"]["metrics"]["mean_return"].shape[1] * runs[f"b_{p}"]["per_iter"]),
                         final_training_success=runs[f"b_{p}"]["metrics"]["mean_policy_success"][:, -5:].mean(1)
                         .tolist()) for p in ("paper", "batched")},
        learned_seed=best, robust_seed=robust_seed, figure5=dict(start_index=pick, rule=rule), timings=timings,
        args=vars(args))
    plot_curves(args.out, runs, hand1)
    plot_robustness(args.out, rows)
    if not args.no_video:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, os.path.join(os.path.dirname(os.path.abspath(__file__)), "render_video.py"),
                        "--policy", os.path.join(args.out, "policy_b_best.npz"), "--out", args.out, "--seed",
                        str(args.eval_seed), "--start-index", str(pick), "--noise-scale", "1"], check=True)
        timings["video"] = dict(run_s=time.perf_counter() - t0)
    summary["total_s"] = time.perf_counter() - t_all
    runfolder.write_json(os.path.join(args.out, "summary.json"), summary)
    report(args.out, summary, rows, per_seed, trajs, pick)
    print(f"wrote {args.out} in {summary['total_s']:.0f} s")
    return 0


def _band(ax, x, y, color, label, log=False):
    import numpy as np

    lo, med, hi = np.percentile(y, [10, 50, 90], axis=0)
    if log:
        floor = 1e-12
        lo, med, hi = (np.maximum(v, floor) for v in (lo, med, hi))
    ax.plot(x, med, color=color, label=label)
    ax.fill_between(x, lo, hi, color=color, alpha=0.2)


def plot_curves(out, runs, hand1):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    for phase, ylabel in (("a", "nominal success of the mean policy"), ("b", "success of the mean policy (x1 noise)")):
        fig, ax = plt.subplots(1, 3, figsize=(16, 4.2))
        for protocol, color in (("paper", "C0"), ("batched", "C1"), ("robust", "C4")):
            if f"{phase}_{protocol}" not in runs:
                continue
            r = runs[f"{phase}_{protocol}"]
            m = r["metrics"]
            ret = m["mean_policy_return"]
            succ = m["mean_policy_success"]
            it = np.arange(1, ret.shape[1] + 1)
            name = "batched, trained and measured at x2" if protocol == "robust" else protocol
            lab = f"{name} ({r['per_iter']} trials/it), median, 10-90 % of {ret.shape[0]} seeds"
            _band(ax[0], it * r["per_iter"], ret, color, lab, log=True)
            _band(ax[1], it * r["per_iter"], succ, color, lab)
            ax[1].plot(it * r["per_iter"], succ.mean(0), color=color, ls=":", lw=1)
            _band(ax[2], np.cumsum(m["wall_s"][0]), succ, color, lab)
        ax[0].set(
            xscale="log",
            yscale="log",
            xlabel="trials (rollouts)",
            ylabel="return of the mean policy",
            title=f"phase ({phase}): expected return",
        )
        ax[1].set(xlabel="trials (rollouts)", ylabel=ylabel, ylim=(-0.05, 1.05), title="success (dotted: mean)")
        ax[2].set(
            xlabel="wall-clock s (all seeds in one program, measured per iteration)",
            ylabel=ylabel,
            ylim=(-0.05, 1.05),
            title="success against wall-clock",
        )
        if phase == "b" and hand1 is not None:
            for a in ax[1:]:
                a.axhline(hand1["success_rate"], color="k", ls="--", lw=1, label="hand-tuned coupling (held-out)")
            ax[0].axhline(max(hand1["mean_return"], 1e-12), color="k", ls="--", lw=1, label="hand-tuned coupling")
        for k, a in enumerate(ax):
            a.legend(fontsize=6, loc="lower left" if k == 0 else "lower right", framealpha=0.6)
        fig.tight_layout()
        fig.savefig(os.path.join(out, f"learning_curves_{phase}.png"), dpi=110)
        plt.close(fig)


def plot_trajectories(out, trajs, pick):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(1, 3, figsize=(15, 4), sharex=True)
    styles = {"none": "C3", "hand": "C2", "learned": "C0", "learned_robust": "C4"}
    for name, (t, ok) in trajs.items():
        for k in range(3):
            ax[k].plot(
                t.time,
                np.asarray(t.cup_pos)[:, k],
                color=styles[name],
                ls="-",
                label=f"cup, {name} coupling ({'in' if ok else 'miss'})",
            )
            ax[k].plot(t.time, np.asarray(t.ball_pos)[:, k], color=styles[name], ls="--", label=f"ball, {name}")
    for k, c in enumerate("xyz"):
        ax[k].set(xlabel="time s", ylabel=f"{c} m", title=f"{c}")
    ax[0].legend(fontsize=7)
    fig.suptitle(
        f"one perturbed start (held-out start {pick}, x1 noise): cup solid, ball dashed; the first start "
        "where the uncoupled primitive misses and the learned coupling catches"
    )
    fig.tight_layout()
    fig.savefig(os.path.join(out, "trajectories.png"), dpi=110)
    plt.close(fig)


def plot_robustness(out, rows):
    import matplotlib

    from mjx_ballcup import env as env_lib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    labels = {"learned": "learned coupling (trained at x1)", "learned_robust": "learned coupling (trained at x2)"}
    for name, c in (("none", "C3"), ("hand", "C2"), ("learned", "C0"), ("learned_robust", "C4")):
        rr = [r for r in rows if r["coupling"] == name]
        if not rr:
            continue
        x = np.array([r["noise_scale"] for r in rr])
        y = np.array([r["success_rate"] for r in rr])
        lo = y - np.array([r["ci95"][0] for r in rr])
        hi = np.array([r["ci95"][1] for r in rr]) - y
        ax.errorbar(x, y, yerr=[lo, hi], color=c, marker="o", capsize=3, label=labels.get(name, f"{name} coupling"))
    ax.set(
        xlabel=f"perturbation, x the training stds ({env_lib.PAPER_POS_STD} m, {env_lib.PAPER_VEL_STD} m/s)",
        ylabel="success (held-out, 95 % CI)",
        ylim=(-0.02, 1.02),
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out, "robustness.png"), dpi=110)
    plt.close(fig)


def report(out, summary, rows, per_seed, trajs, pick):
    import numpy as np

    t = summary["timings"]
    lines = [
        "# Reproduction",
        "",
        f"Total {summary['total_s']:.0f} s on this machine; per program:",
        "",
        "| program | compile s | run s | rollouts |",
        "|---|---|---|---|",
    ]
    for k, v in t.items():
        lines.append(f"| {k} | {v.get('compile_s', 0):.1f} | {v['run_s']:.1f} | {v.get('rollouts', '')} |")
    lines += ["", f"Imitation alone, nominal start: ball in cup {summary['imitation_nominal_success']}.", ""]
    for p in ("paper", "batched"):
        tr = summary["phase_a"][p]["trials_to_first_success"]
        ok = [x for x in tr if x is not None]
        lines.append(
            f"Phase (a), {p} protocol: trials to the first nominal success per seed {tr} (median "
            f"{np.median(ok) if ok else 'n/a'}, {len(ok)}/{len(tr)} seeds); stays successful: "
            f"{summary['phase_a'][p]['successful_ever_after']}."
        )
    lines.append("")
    for p in ("paper", "batched"):
        fs = summary["phase_b"][p]["final_training_success"]
        lines.append(
            f"Phase (b), {p} protocol: {summary['phase_b'][p]['trials']} trials per seed; mean-policy "
            f"success under training noise, last 5 iterations: median {100 * np.median(fs):.0f} % (range "
            f"{100 * min(fs):.0f}-{100 * max(fs):.0f} %)."
        )
    lines += [
        "",
        f"## Held-out robustness ({rows[0]['n']} starts per cell, learned = batched seed {summary['learned_seed']})",
        "",
        "| coupling | noise | success | 95 % CI | mean return |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['coupling']} | x{r['noise_scale']:g} | {100 * r['success_rate']:.1f} % | "
            f"[{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}] | {r['mean_return']:.3g} |"
        )
    lines += [
        "",
        "## Every seed's learned coupling",
        "",
        "| protocol | noise | median success | range | starts |",
        "|---|---|---|---|---|",
    ]
    for p in ("batched", "paper"):
        for scale in (1.0, 2.0):
            v = [r["success_rate"] for r in per_seed if r["protocol"] == p and r["noise_scale"] == scale]
            if v:
                n = next(r["n"] for r in per_seed if r["protocol"] == p)
                lines.append(
                    f"| {p} | x{scale:g} | {100 * np.median(v):.1f} % | {100 * min(v):.1f}-{100 * max(v):.1f} % | {n} |"
                )

    def rate(name, scale):
        r = next((r for r in rows if r["coupling"] == name and r["noise_scale"] == scale), None)
        return None if r is None else r["success_rate"]

    ta = summary["phase_a"]["paper"]["trials_to_first_success"]
    ok = [x for x in ta if x is not None]
    lines += [
        "",
        "## Against the paper",
        "",
        "| quantity | paper (Kober, Mohler & Peters 2008) | here |",
        "|---|---|---|",
        f"| trials to consistent nominal success, phase (a) | {PAPER['trials_a']} | median "
        f"{np.median(ok) if ok else 'n/a'} (paper protocol, {len(ok)}/{len(ta)} seeds) |",
        f"| trials to converge with coupling, phase (b) | {PAPER['trials_b']} | "
        f"{summary['phase_b']['paper']['trials']} (paper protocol) / {summary['phase_b']['batched']['trials']} "
        "(batched), see the curves |",
    ]
    for scale in (1.0, 2.0):
        vals = [rate(n, scale) for n in ("none", "hand", "learned")]
        if None not in vals:
            lines.append(
                f"| success at x{scale:g} (none / hand / learned) | {PAPER['success_x1' if scale == 1 else 'success_x2']}"
                f" | {' / '.join(f'{100 * v:.1f} %' for v in vals)} |"
            )
    l2, h1 = rate("learned", 2.0), rate("hand", 1.0)
    if l2 is not None and h1 is not None:
        lines += [
            "",
            "Robustness bar (learned at double the noise against the PD coupling at the training noise): "
            f"learned at x2 ({100 * l2:.1f} %) >= hand-tuned at x1 ({100 * h1:.1f} %): "
            f"{'met' if l2 >= h1 else 'NOT met'}.",
        ]
        r2 = rate("learned_robust", 2.0)
        if r2 is not None:
            lines.append(
                f"Learned with training at x{summary['args']['robust_noise']:g} (seed "
                f"{summary['robust_seed']} of {summary['args']['robust_seeds']}): x2 {100 * r2:.1f} % -> bar "
                f"{'met' if r2 >= h1 else 'NOT met'}."
            )
    for name in ("learned", "learned_robust"):
        worse = [
            r["noise_scale"]
            for r in rows
            if r["coupling"] == name and r["success_rate"] < (rate("hand", r["noise_scale"]) or 0)
        ]
        if any(r["coupling"] == name for r in rows):
            lines.append(
                f"{name} >= hand-tuned at every noise level: "
                f"{'yes' if not worse else 'no, below it at x' + ', x'.join(f'{w:g}' for w in worse)}."
            )
    lines += [
        "",
        f"Fig. 5 and the video: held-out start {pick} at x1, the first where "
        f"{summary['figure5']['rule']}: "
        + ", ".join(f"{n} {'in' if ok_ else 'miss'}" for n, (_, ok_) in trajs.items())
        + ".",
    ]
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
