"""Reproduce the paper's two learning phases over several seeds, and evaluate the couplings.

  1. imitation of the shipped demonstration (91 kernels), then phase (a): PoWER on w at the nominal
     start, the paper's protocol (1 rollout per iteration, importance sampling over the best 10 of the
     history), all seeds in ONE compiled program (vmap over seeds, lax.scan over iterations);
  2. phase (b) from seed 0's phase-(a) policy: ybar refitted to its nominal rollout, coupling started at
     the hand-tuned gains, PoWER on (w, kappa, delta) under the paper's training perturbations (0.01 m,
     0.1 m/s), batched protocol (S samples x P initial conditions per iteration, the update weighting this
     iteration's samples only: see --reuse-history-b), seeds vmapped;
  3. held-out evaluation (a seed never used in training) of no / hand-tuned / learned coupling at
     noise x1 and x2 with 95 % Wilson intervals.

Writes into --out: phase_a.csv, phase_b.csv (per seed and iteration), eval.json, summary.json,
report.md, learning_curves.png, policy_b_seed*.npz. Tiny sizes for a smoke test:
  python experiments/reproduce.py --out /tmp/r --seeds-a 2 --iterations-a 2 --seeds-b 1 --iterations-b 1 \
      --samples-b 1 --conditions-b 2 --eval-num 4
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--seeds-a", type=int, default=10)
    p.add_argument("--iterations-a", type=int, default=40)
    p.add_argument("--sigma-w-a", type=float, default=5.0)
    p.add_argument("--seeds-b", type=int, default=3)
    p.add_argument("--iterations-b", type=int, default=40)
    p.add_argument("--samples-b", type=int, default=7)
    p.add_argument("--conditions-b", type=int, default=16)
    p.add_argument("--sigma-w-b", type=float, default=2.0)
    p.add_argument("--sigma-kappa", type=float, default=20.0)
    p.add_argument("--sigma-delta", type=float, default=4.0)
    p.add_argument("--reuse-history-b", action="store_true",
                   help="phase b: importance sampling over the whole history (default: this iteration only)")
    p.add_argument("--eval-num", type=int, default=1000)
    p.add_argument("--eval-seed", type=int, default=1_000_003)
    args = p.parse_args(argv)
    for k, v in vars(args).items():
        if isinstance(v, int) and not isinstance(v, bool) and k != "eval_seed" and v < 1:
            p.error(f"--{k.replace('_', '-')} must be >= 1")
        if isinstance(v, float) and not v >= 0:
            p.error(f"--{k.replace('_', '-')} must be >= 0")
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

    os.makedirs(args.out, exist_ok=True)
    t_all = time.perf_counter()
    env = env_lib.load()
    coupled = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=91), num_coupling_kernels=11)
    weights, prim = pipeline.imitate(coupled, demo_lib.load())
    _, sig0 = learn.nominal_rollout(env, coupled, coupling.PolicyParams(weights, prim), 200)
    print(f"imitation: nominal attempt ball in cup {bool(sig0.success)}, return {float(sig0.ret):.3g}", flush=True)

    def vmapped_run(problem, lcfg, theta0, hp, seeds, iterations, name):
        iteration, pcfg = train.make_iteration(problem, lcfg, sharding=None)
        keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(s), ord(name)))(jnp.arange(seeds))
        states = jax.vmap(lambda k: train.init_learner(pcfg, theta0, k))(keys)
        fn = jax.jit(jax.vmap(lambda st: train.run_scan(iteration, st, hp, iterations)))
        t0 = time.perf_counter()
        compiled = fn.lower(states).compile()
        t_c = time.perf_counter() - t0
        t0 = time.perf_counter()
        out, metrics = jax.block_until_ready(compiled(states))
        t_r = time.perf_counter() - t0
        print(f"phase ({name}): {seeds} seeds x {iterations} iterations x {lcfg.rollouts_per_iteration} rollouts "
              f"(+{lcfg.num_conditions} mean-policy): compile {t_c:.1f} s, run {t_r:.1f} s", flush=True)
        return out, jax.device_get(metrics), t_c, t_r

    def write_csv(path, metrics, per_iter):
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["seed", "iteration", "trials"] + list(metrics._fields))
            seeds, iters = np.asarray(metrics.mean_return).shape
            for s in range(seeds):
                for i in range(iters):
                    w.writerow([s, i + 1, (i + 1) * per_iter] + [float(np.asarray(v)[s, i]) for v in metrics])

    # ---- phase (a)
    lcfg_a = train.LearnConfig(num_samples=1, num_conditions=1, horizon=200)
    problem_a, theta_a = train.make_problem(env, coupled, prim, weights, lcfg_a)
    hp_a = train.hyper_params(sigma_w=args.sigma_w_a)
    out_a, m_a, tc_a, tr_a = vmapped_run(problem_a, lcfg_a, theta_a, hp_a, args.seeds_a, args.iterations_a, "a")
    write_csv(os.path.join(args.out, "phase_a.csv"), m_a, 1)
    succ_a = np.asarray(m_a.mean_policy_success)  # (seeds, iterations), deterministic nominal rollout
    first = [int(np.argmax(r >= 1)) + 1 if np.any(r >= 1) else None for r in succ_a]
    stays = [bool(np.all(r[f - 1:] >= 1)) if f else False for r, f in zip(succ_a, first)]
    print(f"phase (a): trials to the first nominal success per seed: {first}; successful ever after: {stays}")

    # ---- phase (b), from seed 0's phase-(a) policy
    params_a = coupling.PolicyParams(problem_a.unravel(jnp.asarray(np.asarray(out_a.power.mean[0]))), prim)
    traj, sig = learn.nominal_rollout(env, coupled, params_a, 200)
    prim_b = pipeline.refit_ybar(coupled, prim, traj)
    w_b = pipeline.coupling_variant(coupled, prim_b, params_a.weights, "hand")
    lcfg_b = train.LearnConfig(num_samples=args.samples_b, num_conditions=args.conditions_b, horizon=200,
                               reuse_history=args.reuse_history_b)
    problem_b, theta_b = train.make_problem(env, coupled, prim_b, w_b, lcfg_b)
    hp_b = train.hyper_params(args.sigma_w_b, args.sigma_kappa, args.sigma_delta, 0.01, 0.1)
    out_b, m_b, tc_b, tr_b = vmapped_run(problem_b, lcfg_b, theta_b, hp_b, args.seeds_b, args.iterations_b, "b")
    write_csv(os.path.join(args.out, "phase_b.csv"), m_b, lcfg_b.rollouts_per_iteration)

    # ---- evaluation on held-out initial conditions
    sharding = None
    if len(jax.devices()) > 1 and args.eval_num % len(jax.devices()) == 0:
        from mjx_ballcup import rollout as rollout_lib

        sharding = rollout_lib.batch_sharding()
    evaluate = pipeline.make_evaluator(env, coupled, 200, sharding=sharding)
    keys = jax.random.split(jax.random.key(args.eval_seed), args.eval_num)
    rows = []
    variants = [("none", w_b._replace(kappa=0 * w_b.kappa, delta=0 * w_b.delta), prim_b),
                ("hand", w_b, prim_b)]
    for s in range(args.seeds_b):
        learned = problem_b.unravel(jnp.asarray(np.asarray(out_b.power.mean[s])))
        variants.append((f"learned_seed{s}", learned, prim_b))
        pipeline.save_policy(os.path.join(args.out, f"policy_b_seed{s}.npz"), coupled,
                             coupling.PolicyParams(learned, prim_b), dict(phase="b", seed=s))
    t0 = time.perf_counter()
    for name, w, p in variants:
        for scale in (1.0, 2.0):
            task = env_lib.TaskParams(pos_std=0.01 * scale, vel_std=0.1 * scale)
            sg = jax.device_get(evaluate(coupling.PolicyParams(w, p), keys, task))
            k = int(np.sum(sg.success))
            lo, hi = pipeline.wilson_interval(k, args.eval_num)
            rows.append(dict(coupling=name, noise_scale=scale, n=args.eval_num, success_rate=k / args.eval_num,
                             ci95=[lo, hi], mean_return=float(np.mean(sg.ret))))
            print(f"  {name:14s} x{scale:g}: success {100 * k / args.eval_num:5.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]")
    t_eval = time.perf_counter() - t0
    with open(os.path.join(args.out, "eval.json"), "w") as f:
        json.dump(dict(eval_seed=args.eval_seed, rows=rows), f, indent=1)

    summary = dict(
        imitation_nominal_success=bool(sig0.success),
        phase_a=dict(seeds=args.seeds_a, iterations=args.iterations_a, trials_to_first_success=first,
                     successful_ever_after=stays, compile_s=tc_a, run_s=tr_a),
        phase_b=dict(seeds=args.seeds_b, iterations=args.iterations_b,
                     trials=args.iterations_b * lcfg_b.rollouts_per_iteration, compile_s=tc_b, run_s=tr_b,
                     final_training_success=[float(np.asarray(m_b.mean_policy_success)[s, -1])
                                             for s in range(args.seeds_b)]),
        eval_s=t_eval, total_s=time.perf_counter() - t_all, args=vars(args))
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    plot(args.out, m_a, m_b, lcfg_b.rollouts_per_iteration)
    report(args.out, summary, rows)
    print(f"wrote {args.out} in {summary['total_s']:.0f} s")
    return 0


def plot(out, m_a, m_b, per_b):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for m, per, label, c in ((m_a, 1, "phase (a), nominal", "C0"), (m_b, per_b, "phase (b), perturbed", "C1")):
        r = np.asarray(m.mean_policy_return)
        x = np.arange(1, r.shape[1] + 1) * per
        med = np.median(r, axis=0)
        ax[0].loglog(x, np.maximum(med, 1e-12), c, label=f"{label}, median of {r.shape[0]} seeds")
        ax[0].fill_between(x, np.maximum(r.min(0), 1e-12), np.maximum(r.max(0), 1e-12), color=c, alpha=0.2)
        s = np.asarray(m.mean_policy_success)
        ax[1 if per == 1 else 2].plot(x, s.mean(0), c, label=f"{label}, mean of {s.shape[0]} seeds")
        ax[1 if per == 1 else 2].fill_between(x, s.min(0), s.max(0), color=c, alpha=0.2)
    ax[0].set(xlabel="trials (rollouts)", ylabel="return of the mean policy", title="expected return")
    ax[1].set(xlabel="trials", ylabel="nominal success", ylim=(-0.05, 1.05), title="phase (a)")
    ax[2].set(xlabel="trials", ylabel="success under training noise", ylim=(-0.05, 1.05), title="phase (b)")
    for a in ax:
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "learning_curves.png"), dpi=110)
    plt.close(fig)


def report(out, summary, rows):
    lines = ["# Reproduction", "", f"Total {summary['total_s']:.0f} s.", "",
             f"Imitation alone, nominal start: ball in cup {summary['imitation_nominal_success']}.", "",
             f"Phase (a), {summary['phase_a']['seeds']} seeds: trials to the first nominal success "
             f"{summary['phase_a']['trials_to_first_success']}.", "",
             "| coupling | noise | success | 95 % CI | mean return |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['coupling']} | x{r['noise_scale']:g} | {100 * r['success_rate']:.1f} % | "
                     f"[{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}] | {r['mean_return']:.3g} |")
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
