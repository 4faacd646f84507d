"""Command line: ``mjx-ballcup <command> ...`` or ``python -m mjx_ballcup <command> ...``.

Commands:
  rollout     a batched closed-loop rollout of a fixed policy (OSC + MJX) over perturbed initial
              conditions; prints what it did and writes summary.json, trajectories.npz and paths.png
  make-demo   make the teacher demonstration (kinematic cup, cross-entropy search, 120 Hz capture)
  learn       imitation, then PoWER: phase a (w, nominal start), phase b (coupling, perturbed starts)
  evaluate    success rates of a saved policy over perturbed initial conditions, with 95 % intervals
  plot        learning curves of a run folder
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _positive_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _nonneg_float(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v >= 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mjx-ballcup", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("rollout", help="batched closed-loop rollout of a fixed policy")
    r.add_argument("--out", required=True, help="run folder (created)")
    r.add_argument("--batch", type=_positive_int, default=64, help="number of perturbed initial conditions")
    r.add_argument("--horizon", type=_positive_int, default=200, help="control steps at 100 Hz (200 = 2 s)")
    r.add_argument("--noise-scale", type=_nonneg_float, default=1.0,
                   help="multiple of the paper's training stds (0.01 m, 0.1 m/s)")
    r.add_argument("--policy", choices=["circle", "hold"], default="circle")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--host-devices", type=_positive_int, default=None,
                   help="XLA CPU devices to shard the batch over (default: the number of cores, at most 8)")
    d = sub.add_parser("make-demo", help="make the teacher demonstration")
    d.add_argument("--out", required=True, help="the .npz to write")
    d.add_argument("--iterations", type=_positive_int, default=15)
    d.add_argument("--population", type=_positive_int, default=400)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--miss-range", type=_nonneg_float, nargs=2, default=[0.06, 0.10], metavar=("MIN", "MAX"),
                   help="how far (m) from the cup's centre the teacher's ball comes down (a near miss)")

    learn = sub.add_parser("learn", help="imitation then PoWER (phase a, b or both)")
    learn.add_argument("--out", required=True, help="run folder")
    learn.add_argument("--phase", choices=["a", "b", "both"], default="both")
    learn.add_argument("--demo", default=None, help="demonstration .npz (default: the shipped one)")
    learn.add_argument("--seed", type=int, default=0)
    learn.add_argument("--kernels", type=_positive_int, default=91)
    learn.add_argument("--coupling-kernels", type=_positive_int, default=11)
    learn.add_argument("--horizon", type=_positive_int, default=200)
    learn.add_argument("--iterations-a", type=_positive_int, default=40)
    learn.add_argument("--samples-a", type=_positive_int, default=1, help="1: the paper's protocol")
    learn.add_argument("--sigma-w-a", type=_nonneg_float, default=5.0)
    learn.add_argument("--iterations-b", type=_positive_int, default=40)
    learn.add_argument("--samples-b", type=_positive_int, default=15)
    learn.add_argument("--conditions-b", type=_positive_int, default=16)
    learn.add_argument("--sigma-w-b", type=_nonneg_float, default=2.0)
    learn.add_argument("--sigma-kappa", type=_nonneg_float, default=20.0)
    learn.add_argument("--sigma-delta", type=_nonneg_float, default=4.0)
    learn.add_argument("--noise-scale", type=_nonneg_float, default=1.0,
                       help="phase b's perturbation as a multiple of the paper's stds (0.01 m, 0.1 m/s)")
    learn.add_argument("--coupling-init", choices=["hand", "zero"], default="hand")
    learn.add_argument("--reuse-history-b", action="store_true",
                       help="phase b: importance sampling over the whole history (default: this iteration's rollouts "
                            "only; under perturbed starts old rollouts that were lucky on their draw dominate)")
    learn.add_argument("--time-varying", action="store_true",
                       help="PoWER's time-varying update in both phases (reward-to-go weighted by kernel activation)")
    learn.add_argument("--adapt-variance-b", action="store_true",
                       help="phase b: exploration std follows the return-weighted spread (needs --samples-b >= 2)")
    learn.add_argument("--sigma-floor", type=_nonneg_float, default=0.1,
                       help="with --adapt-variance-b: the lowest std, as a fraction of the given one")
    learn.add_argument("--checkpoint-every", type=_positive_int, default=10)
    learn.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoints")
    learn.add_argument("--host-devices", type=_positive_int, default=None)

    ev = sub.add_parser("evaluate", help="success rates of a saved policy")
    ev.add_argument("--policy", required=True, help="a policy.npz written by learn")
    ev.add_argument("--out", required=True, help="run folder for eval.json")
    ev.add_argument("--num", type=_positive_int, default=1000, help="initial conditions per setting")
    ev.add_argument("--noise-scale", type=_nonneg_float, nargs="+", default=[1.0, 2.0])
    ev.add_argument("--coupling", choices=["none", "hand", "learned"], nargs="+", default=["none", "hand", "learned"])
    ev.add_argument("--seed", type=int, default=1_000_003, help="held-out seed (never used in training)")
    ev.add_argument("--horizon", type=_positive_int, default=200)
    ev.add_argument("--host-devices", type=_positive_int, default=None)

    pl = sub.add_parser("plot", help="learning curves of a run folder")
    pl.add_argument("--run", required=True)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from mjx_ballcup import _xla

    wanted = getattr(args, "host_devices", None)
    if wanted or "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        _xla.set_host_device_count(wanted or max(1, min(8, os.cpu_count() or 1)))
    handlers = {"rollout": cmd_rollout, "make-demo": cmd_make_demo, "learn": cmd_learn, "evaluate": cmd_evaluate,
                "plot": cmd_plot}
    try:
        return handlers[args.command](args)
    except (ValueError, RuntimeError, OSError) as exc:
        from mjx_ballcup.imitation import DemonstrationError
        from mjx_ballcup.pipeline import PolicyFileError
        from mjx_ballcup.train import CheckpointError

        if isinstance(exc, (DemonstrationError, PolicyFileError, CheckpointError, FileNotFoundError)):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        raise


def cmd_make_demo(args) -> int:
    from mjx_ballcup import demonstration as demo_lib

    demo = demo_lib.make(args.out, iterations=args.iterations, population=args.population, seed=args.seed,
                         miss_range=tuple(args.miss_range), command="mjx-ballcup " + " ".join(sys.argv[1:]))
    print(f"wrote {args.out}; ball in cup with the kinematic cup: {demo.meta['ball_in_cup']}")
    return 0


def _sharding(batch):
    import jax

    from mjx_ballcup import rollout as rollout_lib

    n = len(jax.devices())
    return rollout_lib.batch_sharding(n) if n > 1 and batch % n == 0 else None


def cmd_learn(args) -> int:

    import numpy as np

    from mjx_ballcup import coupling, dmp, learn, pipeline
    from mjx_ballcup import demonstration as demo_lib
    from mjx_ballcup import env as env_lib

    if args.coupling_kernels > args.kernels:
        print(f"error: --coupling-kernels ({args.coupling_kernels}) must not exceed --kernels ({args.kernels})",
              file=sys.stderr)
        return 2
    if args.adapt_variance_b and args.samples_b < 2:
        print("error: --adapt-variance-b needs --samples-b >= 2 (with one rollout per iteration the adapted std is a "
              "random walk)", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    settings = {k: v for k, v in vars(args).items() if k not in ("resume", "out", "host_devices")}
    cfg_path = os.path.join(args.out, "config.json")
    if args.resume:
        if not os.path.exists(cfg_path):
            print(f"error: --resume: {cfg_path} does not exist (no run to resume)", file=sys.stderr)
            return 2
        with open(cfg_path) as f:
            old = json.load(f)
        diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v and k != "phase"}
        if diff:
            print(f"error: --resume with settings that differ from the run's config.json: {diff}", file=sys.stderr)
            return 2
    with open(cfg_path, "w") as f:
        json.dump(settings, f, indent=1)
    env = env_lib.load()
    coupled = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=args.kernels),
                                     num_coupling_kernels=args.coupling_kernels)
    summary = {}
    sum_path = os.path.join(args.out, "summary.json")
    if os.path.exists(sum_path):
        with open(sum_path) as f:
            summary = json.load(f)
    common = dict(horizon=args.horizon, seed=args.seed, checkpoint_every=args.checkpoint_every, resume=args.resume)
    if args.phase in ("a", "both"):
        demo = demo_lib.load(args.demo)
        weights, prim = pipeline.imitate(coupled, demo)
        traj, sig = learn.nominal_rollout(env, coupled, coupling.PolicyParams(weights, prim), args.horizon)
        imitation_success = bool(sig.success)
        print(f"imitation: first nominal attempt return {float(sig.ret):.3g}, ball in cup: {imitation_success}")
        s = learn.PhaseSettings(args.iterations_a, args.samples_a, 1, args.sigma_w_a, 0.0, 0.0, 0.0, 0.0,
                                time_varying=args.time_varying)
        params_a, info = learn.run_phase("a", args.out, env, coupled, weights, prim, s,
                                         sharding=_sharding(args.samples_a + 1), **common)
        traj, sig = learn.nominal_rollout(env, coupled, params_a, args.horizon)
        np.savez(os.path.join(args.out, "phase_a", "nominal.npz"),
                 **{k: np.asarray(v) for k, v in traj._asdict().items() if v is not None})
        info.update(imitation_success=imitation_success, final_nominal_success=bool(sig.success),
                    final_nominal_return=float(sig.ret))
        summary["phase_a"] = info
        print(f"phase (a): nominal success {bool(sig.success)} after {info['trials']} trials")
    if args.phase in ("b", "both"):
        path = os.path.join(args.out, "phase_a", "policy.npz")
        coupled_a, params_a, _ = pipeline.load_policy(path)
        traj, sig = learn.nominal_rollout(env, coupled_a, params_a, args.horizon)
        if not bool(sig.success):
            print("warning: phase (a)'s policy does not catch the ball on the nominal start; ybar is fitted to a "
                  "failed trajectory", file=sys.stderr)
        prim = pipeline.refit_ybar(coupled_a, params_a.primitive, traj)
        weights = pipeline.coupling_variant(coupled_a, prim, params_a.weights, args.coupling_init)
        s = learn.PhaseSettings(args.iterations_b, args.samples_b, args.conditions_b, args.sigma_w_b,
                                args.sigma_kappa, args.sigma_delta, 0.01 * args.noise_scale, 0.1 * args.noise_scale,
                                reuse_history=args.reuse_history_b, time_varying=args.time_varying,
                                adapt_variance=args.adapt_variance_b, sigma_floor=args.sigma_floor)
        params_b, info = learn.run_phase("b", args.out, env, coupled_a, weights, prim, s,
                                         sharding=_sharding((args.samples_b + 1) * args.conditions_b), **common)
        summary["phase_b"] = info
    with open(sum_path, "w") as f:
        json.dump(summary, f, indent=1)
    print(f"wrote {args.out}/summary.json")
    return 0


def cmd_evaluate(args) -> int:
    import jax
    import numpy as np

    from mjx_ballcup import coupling, pipeline
    from mjx_ballcup import env as env_lib

    coupled, params, meta = pipeline.load_policy(args.policy)
    env = env_lib.load()
    evaluate = pipeline.make_evaluator(env, coupled, args.horizon, sharding=_sharding(args.num))
    keys = jax.random.split(jax.random.key(args.seed), args.num)
    rows = []
    for which in args.coupling:
        weights = pipeline.coupling_variant(coupled, params.primitive, params.weights, which)
        p = coupling.PolicyParams(weights, params.primitive)
        for scale in args.noise_scale:
            task = env_lib.TaskParams(pos_std=0.01 * scale, vel_std=0.1 * scale)
            sig = jax.device_get(evaluate(p, keys, task))
            k = int(np.sum(sig.success))
            lo, hi = pipeline.wilson_interval(k, args.num)
            rows.append(dict(coupling=which, noise_scale=scale, n=args.num, successes=k, success_rate=k / args.num,
                             ci95=[lo, hi], mean_return=float(np.mean(sig.ret)), diverged=int(np.sum(sig.diverged))))
            print(f"{which:8s} noise x{scale:<4g}: success {100 * k / args.num:5.1f} % "
                  f"[{100 * lo:.1f}, {100 * hi:.1f}] of {args.num}, mean return {rows[-1]['mean_return']:.3g}")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "eval.json"), "w") as f:
        json.dump(dict(policy=os.path.abspath(args.policy), seed=args.seed, rows=rows), f, indent=1)
    return 0


def cmd_plot(args) -> int:
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    for phase in ("a", "b"):
        path = os.path.join(args.run, f"phase_{phase}", "metrics.csv")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            rows = list(csv.DictReader(f))
        if not rows:
            continue
        trials = [int(r["trials"]) for r in rows]
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
        ax[0].loglog(trials, [max(float(r["mean_return"]), 1e-12) for r in rows], label="exploration rollouts")
        ax[0].loglog(trials, [max(float(r["mean_policy_return"]), 1e-12) for r in rows], label="mean policy")
        ax[0].set(xlabel="trials (rollouts)", ylabel="return", title=f"phase ({phase})")
        ax[0].legend()
        ax[1].plot(trials, [float(r["success_rate"]) for r in rows], label="exploration rollouts")
        ax[1].plot(trials, [float(r["mean_policy_success"]) for r in rows], label="mean policy")
        ax[1].set(xlabel="trials (rollouts)", ylabel="success rate", ylim=(-0.05, 1.05))
        ax[1].legend()
        fig.tight_layout()
        out = os.path.join(args.run, f"learning_curve_{phase}.png")
        fig.savefig(out, dpi=110)
        plt.close(fig)
        made.append(out)
    if not made:
        print(f"error: no phase_a/metrics.csv or phase_b/metrics.csv under {args.run!r}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(made))
    return 0


def cmd_rollout(args) -> int:  # noqa: C901
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib

    if args.horizon < 2:
        print("error: --horizon must be at least 2", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    env = env_lib.load()
    cfg = rollout_lib.RolloutConfig(horizon=args.horizon)
    policy = (rollout_lib.circle_policy(env, 0.05, 1.0) if args.policy == "circle" else rollout_lib.hold_policy(env))
    params = jnp.ones((args.batch,)) if args.policy == "circle" else jnp.zeros((args.batch, 3))
    task = env_lib.TaskParams(pos_std=0.01 * args.noise_scale, vel_std=0.1 * args.noise_scale)
    keys = jax.random.split(jax.random.key(args.seed), args.batch)
    data = jax.vmap(lambda k: env_lib.reset(k, env, task))(keys)
    ndev = len(jax.devices())
    ndev = ndev if args.batch % ndev == 0 else 1
    data, params = jax.device_put((data, params), rollout_lib.batch_sharding(ndev))
    ro = rollout_lib.make_rollout(env, policy, cfg)

    def single(p, d):
        traj, _ = ro(p, d)
        return traj, rollout_lib.signals(env, traj)

    def run(p, d):
        return rollout_lib.map_batch(single, p, d, sharding=rollout_lib.batch_sharding(ndev))

    print(f"{env}\nrollout: {args.batch} x {cfg.duration:.2f} s, policy {args.policy}, noise x{args.noise_scale}, "
          f"{ndev} device(s)", flush=True)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(params, data).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj, sig = jax.block_until_ready(compiled(params, data))
    t_run = time.perf_counter() - t0
    steps = args.batch * args.horizon * cfg.substeps(env)
    err = np.linalg.norm(np.asarray(traj.target_pos) - np.asarray(traj.cup_pos), axis=-1)
    tilt = np.degrees(np.arccos(np.clip(np.asarray(traj.cup_rot)[..., 2, 2], -1, 1)))
    summary = dict(command="rollout", batch=args.batch, horizon=args.horizon, duration_s=cfg.duration,
                   policy=args.policy, noise_scale=args.noise_scale, seed=args.seed, devices=ndev,
                   compile_s=t_compile, run_s=t_run, env_steps_per_s=steps / t_run,
                   rollouts_per_s=args.batch / t_run, mean_return=float(jnp.mean(sig.ret)),
                   success_rate=float(jnp.mean(sig.success)), diverged=int(jnp.sum(sig.diverged)),
                   tracking_error_rms_m=float(np.sqrt(np.mean(err**2))), cup_tilt_max_deg=float(tilt.max()))
    print(f"compiled in {t_compile:.1f} s; ran in {t_run:.2f} s: {summary['env_steps_per_s']:.0f} env-steps/s, "
          f"{summary['rollouts_per_s']:.1f} rollouts/s")
    print(f"mean return {summary['mean_return']:.3g}, success {100 * summary['success_rate']:.1f} %, "
          f"diverged {summary['diverged']}, cup tracking RMS {1e3 * summary['tracking_error_rms_m']:.2f} mm, "
          f"max tilt {summary['cup_tilt_max_deg']:.2f} deg")
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    np.savez_compressed(os.path.join(args.out, "trajectories.npz"),
                        **{k: np.asarray(v) for k, v in traj._asdict().items() if v is not None},
                        ret=np.asarray(sig.ret), success=np.asarray(sig.success))
    plot_paths(os.path.join(args.out, "paths.png"), traj, env, title=f"{args.batch} rollouts, policy {args.policy}")
    print(f"wrote {args.out}/summary.json, trajectories.npz, paths.png")
    return 0


def plot_paths(path, traj, env, title="", max_lines=16):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cup, ball, t = np.asarray(traj.cup_pos), np.asarray(traj.ball_pos), np.asarray(traj.time)[0]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    for b in range(min(max_lines, cup.shape[0])):
        axes[0].plot(cup[b, :, 0], cup[b, :, 2], "C0", lw=1, alpha=0.7)
        axes[0].plot(ball[b, :, 0], ball[b, :, 2], "C1", lw=0.8, alpha=0.6)
        for k in range(3):
            axes[k + 1].plot(t, cup[b, :, k], "C0", lw=1, alpha=0.7)
            axes[k + 1].plot(t, ball[b, :, k], "C1", lw=0.8, alpha=0.6)
    axes[0].set(xlabel="x (m)", ylabel="z (m)", title="paths in the x-z plane (cup blue, ball orange)")
    axes[0].set_aspect("equal", adjustable="datalim")
    for k, name in enumerate("xyz"):
        axes[k + 1].set(xlabel="time (s)", ylabel=f"{name} (m)", title=f"{name}: cup (blue), ball (orange)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
