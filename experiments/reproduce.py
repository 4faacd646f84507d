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

Writes into --out: phase_a.csv, phase_b.csv (protocol, seed, iteration, trials, wall_s, metrics),
eval.json, per_seed.json, summary.json, report.md, learning_curves_a.png, learning_curves_b.png,
trajectories.png/.npz, robustness.png, policy_a_hand.npz (phase b's start), policy_b_best.npz,
policy_b_robust.npz, catch.gif, catch_strip.png, catch.json.
Tiny sizes for a smoke test:
  python experiments/reproduce.py --out /tmp/r --seeds 2 --iterations-a 2 --iterations-a-batched 1 \\
      --samples-a-batched 2 --iterations-b 1 --samples-b 2 --conditions-b 2 --iterations-b-paper 1 \\
      --samples-b-paper 2 --monitor-b 2 --robust-seeds 0 --eval-num 4 --per-seed-num 4 --sweep 0 2 --no-video
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import subprocess
import sys
import time

PAPER = dict(
    trials_a="60-80",
    trials_b="600-800",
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
    p.add_argument("--eval-seed", type=int, default=1_000_003)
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
    from mjx_ballcup import _xla

    _xla.set_host_device_count(os.cpu_count() or 1)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_ballcup import coupling, dmp, learn, pipeline, train
    from mjx_ballcup import demonstration as demo_lib
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib

    os.makedirs(args.out, exist_ok=True)
    t_all = time.perf_counter()
    ndev = len(jax.devices())

    def seed_sharding(seeds):
        return rollout_lib.batch_sharding(ndev) if ndev > 1 and seeds % ndev == 0 else None

    def chunk(batch, seeds):  # runs per device x chunk stays within one device's good vmap size (map_batch)
        sh = seed_sharding(seeds)
        return max(1, min(batch, 256 // (seeds // (sh.mesh.size if sh else 1))))

    env = env_lib.load()
    coupled = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=91), num_coupling_kernels=11)
    weights, prim = pipeline.imitate(coupled, demo_lib.load())
    _, sig0 = learn.nominal_rollout(env, coupled, coupling.PolicyParams(weights, prim), 200)
    print(f"imitation: nominal attempt ball in cup {bool(sig0.success)}, return {float(sig0.ret):.3g}", flush=True)
    timings = {}

    def seeds_run(problem, lcfg, theta0, hp, iterations, name, seeds):
        iteration, pcfg = train.make_iteration(problem, lcfg, sharding=None)
        tag = sum(map(ord, name))  # each program its own seeds
        keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(s), tag))(jnp.arange(seeds))
        states = jax.vmap(lambda k: train.init_learner(pcfg, theta0, k))(keys)
        fn = jax.jit(lambda st, h: train.run_seeds(iteration, st, h, iterations, sharding=seed_sharding(seeds)))
        t0 = time.perf_counter()
        compiled = fn.lower(states, hp).compile()
        t_c = time.perf_counter() - t0
        t0 = time.perf_counter()
        out, metrics = jax.block_until_ready(compiled(states, hp))
        t_r = time.perf_counter() - t0
        rollouts = seeds * iterations * lcfg.batch_size
        print(
            f"{name}: {seeds} seeds x {iterations} iterations x {lcfg.rollouts_per_iteration} trials "
            f"(+{lcfg.batch_size - lcfg.rollouts_per_iteration} mean-policy rollouts): compile {t_c:.1f} s, run "
            f"{t_r:.1f} s, {rollouts / t_r:.1f} rollouts/s",
            flush=True,
        )
        timings[name] = dict(
            compile_s=t_c,
            run_s=t_r,
            rollouts=rollouts,
            seeds=seeds,
            iterations=iterations,
            trials_per_iteration=lcfg.rollouts_per_iteration,
            batch_per_iteration=lcfg.batch_size,
        )
        return out, jax.device_get(metrics), t_r / iterations

    rows_csv = {"a": [], "b": []}

    def record(phase, protocol, metrics, per_iter, sec_per_iter):
        m = metrics
        seeds, iters = np.asarray(m.mean_return).shape
        for s in range(seeds):
            for i in range(iters):
                rows_csv[phase].append(
                    [protocol, s, i + 1, (i + 1) * per_iter, (i + 1) * sec_per_iter]
                    + [float(np.asarray(v)[s, i]) for v in m]
                )

    # ---- phase (a), both protocols
    runs = {}
    for protocol, s, iters, reuse in (
        ("paper", 1, args.iterations_a, True),
        ("batched", args.samples_a_batched, args.iterations_a_batched, False),
    ):
        lcfg = train.LearnConfig(
            num_samples=s,
            num_conditions=1,
            horizon=200,
            reuse_history=reuse,
            time_varying=args.time_varying,
            chunk_size=chunk(s + 1, args.seeds),
        )
        problem_a, theta_a = train.make_problem(env, coupled, prim, weights, lcfg)
        hp_a = train.hyper_params(sigma_w=args.sigma_w_a)
        out, m, spi = seeds_run(problem_a, lcfg, theta_a, hp_a, iters, f"a_{protocol}", args.seeds)
        record("a", protocol, m, s, spi)
        succ = np.asarray(m.mean_policy_success)  # (seeds, iterations), the deterministic nominal rollout
        first = [int(np.argmax(r >= 1)) + 1 if np.any(r >= 1) else None for r in succ]
        stays = [bool(np.all(r[f - 1 :] >= 1)) if f else False for r, f in zip(succ, first)]
        trials = [None if f is None else f * s for f in first]
        runs[f"a_{protocol}"] = dict(
            out=out,
            metrics=m,
            per_iter=s,
            sec_per_iter=spi,
            trials_to_success=trials,
            stays=stays,
            unravel=problem_a.unravel,
        )
        print(
            f"phase (a) {protocol}: trials to the first nominal success per seed {trials}; successful ever "
            f"after {stays}",
            flush=True,
        )

    # ---- phase (b) from seed 0's paper-protocol phase-(a) policy
    ra = runs["a_paper"]
    params_a = coupling.PolicyParams(ra["unravel"](jnp.asarray(np.asarray(ra["out"].power.mean[0]))), prim)
    traj_a, sig_a = learn.nominal_rollout(env, coupled, params_a, 200)
    prim_b = pipeline.refit_ybar(coupled, prim, traj_a)
    w_hand = pipeline.coupling_variant(coupled, prim_b, params_a.weights, "hand")
    hp_b = train.hyper_params(args.sigma_w_b, args.sigma_kappa, args.sigma_delta, 0.01, 0.1)
    hp_robust = train.hyper_params(
        args.sigma_w_b, args.sigma_kappa, args.sigma_delta, 0.01 * args.robust_noise, 0.1 * args.robust_noise
    )
    jobs = [
        ("paper", args.samples_b_paper, 1, args.iterations_b_paper, True, args.monitor_b, args.seeds, hp_b),
        ("batched", args.samples_b, args.conditions_b, args.iterations_b, False, 0, args.seeds, hp_b),
    ]
    if args.robust_seeds:
        jobs.append(
            ("robust", args.samples_b, args.conditions_b, args.iterations_b, False, 0, args.robust_seeds, hp_robust)
        )
    for protocol, s, c, iters, reuse, mon, seeds, hp in jobs:
        lcfg = train.LearnConfig(
            num_samples=s,
            num_conditions=c,
            horizon=200,
            reuse_history=reuse,
            eval_conditions=mon,
            time_varying=args.time_varying,
        )
        lcfg = dataclasses.replace(lcfg, chunk_size=chunk(lcfg.batch_size, seeds))
        problem_b, theta_b = train.make_problem(env, coupled, prim_b, w_hand, lcfg)
        out, m, spi = seeds_run(problem_b, lcfg, theta_b, hp, iters, f"b_{protocol}", seeds)
        record("b", protocol, m, s * c, spi)
        runs[f"b_{protocol}"] = dict(out=out, metrics=m, per_iter=s * c, sec_per_iter=spi, unravel=problem_b.unravel)
    fields = list(train.IterationMetrics._fields)
    for phase in ("a", "b"):
        with open(os.path.join(args.out, f"phase_{phase}.csv"), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["protocol", "seed", "iteration", "trials", "wall_s"] + fields)
            w.writerows(rows_csv[phase])

    # ---- held-out evaluation
    t0 = time.perf_counter()
    shard = rollout_lib.batch_sharding(ndev) if ndev > 1 else None
    evaluate = pipeline.make_evaluator(env, coupled, 200, sharding=shard)

    def success(weights_, scale, n):
        n_ = n + (-n) % ndev  # whole shards; the extra starts are dropped below
        keys = jax.random.split(jax.random.key(args.eval_seed), n_)
        task = env_lib.TaskParams(pos_std=0.01 * scale, vel_std=0.1 * scale)
        sg = jax.device_get(evaluate(coupling.PolicyParams(weights_, prim_b), keys, task))
        k = int(np.sum(sg.success[:n]))
        lo, hi = pipeline.wilson_interval(k, n)
        return dict(
            n=n,
            successes=k,
            success_rate=k / n,
            ci95=[lo, hi],
            mean_return=float(np.mean(sg.ret[:n])),
            diverged=int(np.sum(sg.diverged[:n])),
        )

    def learned(run, s):
        return runs[run]["unravel"](jnp.asarray(np.asarray(runs[run]["out"].power.mean[s])))

    def select(run, filename, **meta):
        """The run's seed with the best mean-policy training success over its last 5 iterations, saved."""
        tail = np.asarray(runs[run]["metrics"].mean_policy_success)[:, -5:].mean(1)
        seed = int(np.argmax(tail))
        w = learned(run, seed)
        pipeline.save_policy(os.path.join(args.out, filename), coupled, coupling.PolicyParams(w, prim_b),
                             dict(phase="b", seed=seed, selected_by="training success, last 5 iterations", **meta))
        return seed, w

    best, w_best = select("b_batched", "policy_b_best.npz", protocol="batched")
    variants = [
        ("none", pipeline.coupling_variant(coupled, prim_b, params_a.weights, "none")),
        ("hand", w_hand),
        ("learned", w_best),
    ]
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
            print(
                f"  {name:8s} x{scale:<4g}: success {100 * r['success_rate']:5.1f} % "
                f"[{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}]",
                flush=True,
            )
    per_seed = []
    for run in ("b_batched", "b_paper"):
        for s in range(args.seeds):
            w_ = learned(run, s)
            for scale in (1.0, 2.0):
                per_seed.append(
                    dict(protocol=run[2:], seed=s, noise_scale=scale, **success(w_, scale, args.per_seed_num))
                )
    timings["evaluation"] = dict(run_s=time.perf_counter() - t0)
    with open(os.path.join(args.out, "eval.json"), "w") as f:
        json.dump(dict(eval_seed=args.eval_seed, learned_seed=best, rows=rows), f, indent=1)
    with open(os.path.join(args.out, "per_seed.json"), "w") as f:
        json.dump(dict(eval_seed=args.eval_seed, rows=per_seed), f, indent=1)

    # ---- Fig. 5: one perturbed start at x1, the first held-out one on which the uncoupled primitive misses and
    # the learned coupling catches (the rule is fixed here; the rates above say how typical that is)
    def ro(params_, d0_):  # the same compiled single rollout as the nominal ones above
        return learn.nominal_rollout(env, coupled, params_, 200, d0_)

    task1 = env_lib.TaskParams(pos_std=0.01, vel_std=0.1)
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
    np.savez(
        os.path.join(args.out, "trajectories.npz"),
        start_index=pick,
        **{
            f"{n}_{k}": np.asarray(getattr(t, k))
            for n, (t, _) in trajs.items()
            for k in ("time", "cup_pos", "ball_pos")
        },
    )
    plot_trajectories(args.out, trajs, pick)
    pipeline.save_policy(
        os.path.join(args.out, "policy_a_hand.npz"),
        coupled,
        coupling.PolicyParams(w_hand, prim_b),
        dict(phase="a", seed=0, coupling="hand-tuned: the start of phase (b)"),
    )

    hand1 = next(r for r in rows if r["coupling"] == "hand" and r["noise_scale"] == 1.0) if 1.0 in args.sweep else None
    summary = dict(
        imitation_nominal_success=bool(sig0.success),
        phase_a_policy_nominal_success=bool(sig_a.success),
        phase_a={
            p: dict(
                trials_to_first_success=runs[f"a_{p}"]["trials_to_success"],
                successful_ever_after=runs[f"a_{p}"]["stays"],
            )
            for p in ("paper", "batched")
        },
        phase_b={
            p: dict(
                trials=int(np.asarray(runs[f"b_{p}"]["metrics"].mean_return).shape[1] * runs[f"b_{p}"]["per_iter"]),
                final_training_success=np.asarray(runs[f"b_{p}"]["metrics"].mean_policy_success)[:, -5:]
                .mean(1)
                .tolist(),
            )
            for p in ("paper", "batched")
        },
        learned_seed=best,
        robust_seed=robust_seed,
        figure5=dict(start_index=pick, rule=rule),
        timings=timings,
        args=vars(args),
    )
    plot_curves(args.out, runs, hand1)
    plot_robustness(args.out, rows)
    if not args.no_video:
        t0 = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                os.path.join(os.path.dirname(os.path.abspath(__file__)), "render_video.py"),
                "--policy",
                os.path.join(args.out, "policy_b_best.npz"),
                "--out",
                args.out,
                "--seed",
                str(args.eval_seed),
                "--start-index",
                str(pick),
                "--noise-scale",
                "1",
            ],
            check=True,
        )
        timings["video"] = dict(run_s=time.perf_counter() - t0)
    summary["total_s"] = time.perf_counter() - t_all
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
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
            ret = np.asarray(m.mean_policy_return)
            succ = np.asarray(m.mean_policy_success)
            it = np.arange(1, ret.shape[1] + 1)
            name = "batched, trained and measured at x2" if protocol == "robust" else protocol
            lab = f"{name} ({r['per_iter']} trials/it), median, 10-90 % of {ret.shape[0]} seeds"
            _band(ax[0], it * r["per_iter"], ret, color, lab, log=True)
            _band(ax[1], it * r["per_iter"], succ, color, lab)
            ax[1].plot(it * r["per_iter"], succ.mean(0), color=color, ls=":", lw=1)
            _band(ax[2], it * r["sec_per_iter"], succ, color, lab)
        ax[0].set(
            xscale="log",
            yscale="log",
            xlabel="trials (rollouts)",
            ylabel="return of the mean policy",
            title=f"phase ({phase}): expected return",
        )
        ax[1].set(xlabel="trials (rollouts)", ylabel=ylabel, ylim=(-0.05, 1.05), title="success (dotted: mean)")
        ax[2].set(
            xlabel="wall-clock s (all seeds in one program)",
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
        xlabel="perturbation, x the training stds (0.01 m, 0.1 m/s)",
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
            f"Bar of issue 5: learned at x2 ({100 * l2:.1f} %) >= hand-tuned at x1 ({100 * h1:.1f} %): "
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
