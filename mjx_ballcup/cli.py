"""Command line: ``mjx-ballcup <command> ...`` or ``python -m mjx_ballcup <command> ...``.

Commands:
  rollout   a batched closed-loop rollout of a fixed policy (OSC + MJX) over perturbed initial
            conditions; prints what it did and writes summary.json, trajectories.npz and paths.png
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
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from mjx_ballcup import _xla

    if args.host_devices or "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        _xla.set_host_device_count(args.host_devices or max(1, min(8, os.cpu_count() or 1)))
    if args.command == "rollout":
        return cmd_rollout(args)
    return 2


def cmd_rollout(args) -> int:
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
        for k, name in enumerate("xyz"):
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
