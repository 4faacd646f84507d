"""One compiled PoWER iteration (ask, batched closed-loop rollouts, returns, tell): wall time against batch.

The phase-(b) problem of the package (coupled DMP from the shipped demonstration, hand-tuned start,
perturbed starts at the training stds), S samples x P starts plus the mean policy on the same P starts,
the batch sharded over the host devices (MJX; the C backend runs on one), the physics of each ``--backends`` in
turn. Per batch size: compile time of the iteration, median wall
time of --iterations iterations run as a Python loop over the compiled step (the learner state stays on
the devices; ``--donate`` donates it), XLA buffer sizes and the process's peak RSS.

Writes ``<out>/power_iteration.json`` and ``.md``. Example:
  python benchmarks/power_iteration.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument(
        "--samples",
        type=int,
        nargs="+",
        default=[1, 3, 7, 15, 31],
        help="S per iteration; the batch is (S + 1) x P rollouts",
    )
    p.add_argument("--conditions", type=int, default=16, help="P perturbed starts per sample")
    p.add_argument("--horizon", type=int, default=200)
    p.add_argument("--iterations", type=int, default=4, help="timed iterations per batch size")
    p.add_argument("--host-devices", type=int, default=2)
    p.add_argument("--donate", action="store_true", help="donate the learner state to the step")
    p.add_argument("--backends", nargs="+", default=["mjx"], choices=["mjx", "c"],
                   help="physics backends, measured one after the other in this run")
    args = p.parse_args(argv)
    if min(args.samples + [args.conditions, args.horizon, args.iterations, args.host_devices]) < 1:
        p.error("samples, conditions, horizon, iterations and host-devices must be >= 1")
    return args


def main(argv=None):
    args = parse(argv)
    from mjx_ballcup import _xla

    if args.host_devices > 1:
        _xla.set_host_device_count(args.host_devices)
    import jax
    import mujoco
    import numpy as np

    from mjx_ballcup import build, coupling, dmp, physics, train
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import demonstration as demo_lib
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib
    from mjx_ballcup.bench import machine_meta, write_markdown
    from mjx_ballcup.strategies import power

    env = env_lib.load()
    meta = machine_meta(jax, mujoco, args)
    coupled = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=91), num_coupling_kernels=11)
    weights, prim = build.imitate(coupled, demo_lib.load())
    w0 = coupling.hand_tuned(coupled, prim, weights.w)
    strategy_cfg = power.Config(sigma=(2.0, 20.0, 4.0), reuse_history=False)
    ndev = min(args.host_devices, len(jax.devices()))
    rows = []
    for backend, s in [(bk, s) for bk in args.backends for s in args.samples]:
        phase = config_lib.PhaseConfig(iterations=1, samples=s, conditions=args.conditions, noise_scale=1.0,
                                       strategy=strategy_cfg)
        sizes = build.sizes(phase)
        b = sizes.batch_size
        split = ndev > 1 and b % ndev == 0 and physics.shardable(backend)
        shard = rollout_lib.batch_sharding(ndev) if split else None
        problem, theta0, _ = build.make_problem(env, coupled, prim, w0, rollout_lib.RolloutConfig(
            horizon=args.horizon), backend)
        strategy = build.make_strategy(phase, problem, theta0.size)
        hp = build.hyper_params(strategy, phase, env_lib.ALPHA)
        iteration = train.make_iteration(problem, sizes, strategy, sharding=shard)
        state = train.init_learner(strategy, theta0, jax.random.key(0))
        h = hp
        if shard is not None:
            rep = jax.sharding.NamedSharding(shard.mesh, jax.sharding.PartitionSpec())
            state, h = jax.device_put((state, hp), rep)
        t0 = time.perf_counter()
        step = jax.jit(iteration, donate_argnums=(0,) if args.donate else ()).lower(state, h).compile()
        compile_s = time.perf_counter() - t0
        state, m = jax.block_until_ready(step(state, h))  # warm
        times = []
        for _ in range(args.iterations):
            t0 = time.perf_counter()
            state, m = jax.block_until_ready(step(state, h))
            times.append(time.perf_counter() - t0)
        mem = None
        try:
            ma = step.memory_analysis()
            mem = int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
        except Exception:  # noqa: BLE001
            pass
        sec = float(np.median(times))
        row = dict(
            backend=backend,
            samples=s,
            conditions=args.conditions,
            batch=b,
            horizon=args.horizon,
            devices=shard.mesh.size if shard else 1,
            compile_s=compile_s,
            seconds_median=sec,
            seconds_min=float(min(times)),
            seconds_max=float(max(times)),
            rollouts_per_s=b / sec,
            env_steps_per_s=b * args.horizon * 5 / sec,
            xla_bytes=mem,
            peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            donate=args.donate,
        )
        rows.append(row)
        print(
            f"{backend}: S={s:3d} x P={args.conditions} (+mean) = {b:4d} rollouts of {args.horizon} steps: compile "
            f"{compile_s:5.1f} s, iteration {sec:6.2f} s (min {min(times):.2f}, max {max(times):.2f}), "
            f"{b / sec:6.1f} rollouts/s",
            flush=True,
        )
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "power_iteration.json"), "w") as f:
        json.dump(dict(meta=meta, rows=rows), f, indent=1)
    lines = [
        f"{meta.get('cpu_model', meta['machine'])}, {meta['cpu_count']} cores, jax {meta['jax']}, "
        f"mujoco {meta['mujoco']}; phase-(b) iteration, horizon {args.horizon} control steps "
        f"({args.horizon * 0.01:g} s), donate {args.donate}",
        "",
        "| physics | S | P | rollouts / iteration | devices | compile s | iteration s (median) | min-max | "
        "rollouts/s | XLA buffers MB | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        mem = f"{r['xla_bytes'] / 2**20:.0f}" if r["xla_bytes"] else ""
        lines.append(
            f"| {r['backend']} | {r['samples']} | {r['conditions']} | {r['batch']} | {r['devices']} | "
            f"{r['compile_s']:.1f} | "
            f"{r['seconds_median']:.2f} | {r['seconds_min']:.2f}-{r['seconds_max']:.2f} | "
            f"{r['rollouts_per_s']:.1f} | {mem} | {r['peak_rss_mb']:.0f} |"
        )
    write_markdown(args.out, "power_iteration", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
