"""Closed-loop rollouts per second: MJX (batched, OSC + a fixed policy) against C MuJoCo.

Rows, all for the shipped model and the same horizon:
  mjx_closed_loop   MJX, OSC + circle policy in the loop, batch sizes 1 .. 1024, ahead-of-time compiled
  c_rollout         C MuJoCo ``mujoco.rollout`` on all cores, open loop (same env-steps)
  c_python_loop     a Python loop of mj_step1 / NumPy OSC / mj_step2 (closed loop, what a user would write)
  mjx_xla_defaults  MJX at one small batch with XLA's default CPU flags (a subprocess), to show what the
                    flags of mjx_ballcup/_xla.py do

Writes ``<out>/rollouts_per_second.json`` and prints a markdown table. Example:
  python benchmarks/rollouts_per_second.py --out runs/bench --batch-sizes 1 16 256 1024
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time


def parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="run folder for the JSON")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1024])
    p.add_argument("--horizon", type=int, default=200, help="control steps (100 Hz); 200 = 2 s")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--host-devices", type=int, default=2,
                   help="XLA CPU devices to shard the batch over (a batch not divisible by it runs on one)")
    p.add_argument("--physics-only-batches", type=int, nargs="*", default=[256],
                   help="batch sizes for MJX physics-only rows (mjx.step alone, no OSC)")
    p.add_argument("--python-loop-rollouts", type=int, default=4)
    p.add_argument("--defaults-batch", type=int, default=16, help="batch for the XLA-defaults row (0: skip)")
    p.add_argument("--defaults-horizon", type=int, default=20)
    p.add_argument("--only-mjx", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    for b in args.batch_sizes + args.physics_only_batches:
        if b < 1:
            p.error(f"batch sizes must be >= 1, got {b}")
    if args.horizon < 2 or args.repeats < 1 or args.host_devices < 1:
        p.error("horizon must be >= 2, repeats and host-devices >= 1")
    return args


def main():
    args = parse()
    from mjx_ballcup import _xla

    if args.host_devices > 1:
        _xla.set_host_device_count(args.host_devices)
    import mjx_ballcup  # noqa: F401  (XLA flags before jax)
    import jax
    import mujoco
    import numpy as np

    from mjx_ballcup import env as env_lib
    from mjx_ballcup import osc
    from mjx_ballcup import rollout as rollout_lib

    sys.path.insert(0, os.path.dirname(__file__))
    import numpy_reference

    env = env_lib.load()
    cfg = rollout_lib.RolloutConfig(horizon=args.horizon)
    sub = cfg.substeps(env)
    steps_per_rollout = args.horizon * sub
    policy = rollout_lib.circle_policy(env, radius=0.05, period=1.0)
    ro = rollout_lib.make_rollout(env, policy, cfg)
    devices = jax.devices()

    def single(radius, data):
        traj, _ = ro(radius, data)
        return rollout_lib.signals(env, traj).ret + traj.cup_pos[-1].sum()  # depends on the whole rollout

    def physics_single(radius, data):
        from mujoco import mjx

        d = jax.lax.fori_loop(0, steps_per_rollout, lambda i, d: mjx.step(env.mjx_model, d), data)
        return d.qpos.sum() + radius

    rows = []
    meta = dict(machine=platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
                devices=[str(d) for d in devices[: args.host_devices]], jax=jax.__version__,
                mujoco=mujoco.__version__, xla_flags=os.environ.get("XLA_FLAGS", ""),
                solver=dict(iterations=int(env.mj_model.opt.iterations), ls_iterations=int(env.mj_model.opt.ls_iterations)),
                horizon=args.horizon, control_dt=cfg.control_dt, sim_dt=env.timestep)
    try:
        with open("/proc/cpuinfo") as f:
            meta["cpu_model"] = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass

    jobs = [("mjx_closed_loop", single, b) for b in args.batch_sizes]
    jobs += [("mjx_physics_only", physics_single, b) for b in args.physics_only_batches]
    for kind, fn, b in jobs:
        ndev = args.host_devices if b % args.host_devices == 0 else 1
        shard = rollout_lib.batch_sharding(ndev)
        batched = lambda r, d, fn=fn, shard=shard: rollout_lib.map_batch(fn, r, d, sharding=shard).sum()
        keys = jax.random.split(jax.random.key(0), b)
        data = jax.vmap(lambda k: env_lib.reset(k, env))(keys)
        radii = jax.numpy.ones((b,))
        data, radii = jax.device_put((data, radii), shard)
        t0 = time.perf_counter()
        compiled = jax.jit(batched).lower(radii, data).compile()
        compile_s = time.perf_counter() - t0
        compiled(radii, data).block_until_ready()
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            compiled(radii, data).block_until_ready()
            times.append(time.perf_counter() - t0)
        best = min(times)
        mem = None
        try:
            ma = compiled.memory_analysis()
            mem = int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
        except Exception:  # noqa: BLE001 - not every backend reports it
            pass
        row = dict(kind=kind, batch=b, compile_s=compile_s, seconds=best,
                   env_steps_per_s=b * steps_per_rollout / best, rollouts_per_s=b / best, peak_bytes=mem,
                   devices=ndev)
        rows.append(row)
        print(f"{kind} B={b:5d} on {ndev} device(s): compile {compile_s:6.1f} s, {best:8.3f} s/batch, "
              f"{row['env_steps_per_s']:10.0f} env-steps/s, {row['rollouts_per_s']:8.1f} rollouts/s", flush=True)

    if not args.only_mjx:
        # C MuJoCo, open loop, all cores: the same env-steps as the largest MJX batch
        from mujoco import rollout as c_rollout

        m = env.mj_model
        b = max(args.batch_sizes)
        nthread = os.cpu_count() or 1
        datas = [mujoco.MjData(m) for _ in range(nthread)]
        d0 = mujoco.MjData(m)
        d0.qpos[:] = env.nominal_qpos
        mujoco.mj_forward(m, d0)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state0 = np.zeros(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d0, state0, spec)
        init = np.tile(state0, (b, 1))
        ctrl = np.tile(d0.qfrc_bias[:7], (b, steps_per_rollout, 1))  # gravity-compensating hold torques
        c_rollout.rollout(m, datas, init[:2], ctrl[:2])  # warm-up
        t0 = time.perf_counter()
        c_rollout.rollout(m, datas, init, ctrl)
        sec = time.perf_counter() - t0
        rows.append(dict(kind="c_rollout", batch=b, threads=nthread, seconds=sec,
                         env_steps_per_s=b * steps_per_rollout / sec, rollouts_per_s=b / sec))
        print(f"C mujoco.rollout ({nthread} threads, open loop) B={b}: {b * steps_per_rollout / sec:10.0f} env-steps/s")

        # the plain Python closed loop with the same OSC in NumPy
        gains = osc.OSCGains()
        home = env.cup_home_pos.astype(np.float64)
        w = 2 * np.pi

        def target(t):
            r = 0.05
            return (home + r * np.array([np.cos(w * t) - 1, 0, np.sin(w * t)]),
                    r * w * np.array([-np.sin(w * t), 0, np.cos(w * t)]),
                    -r * w * w * np.array([np.cos(w * t), 0, np.sin(w * t)]))

        nroll = args.python_loop_rollouts
        t0 = time.perf_counter()
        for _ in range(nroll):
            numpy_reference.closed_loop_rollout(env, env.nominal_qpos, env.nominal_qvel, target, args.horizon, sub, gains)
        sec = time.perf_counter() - t0
        rows.append(dict(kind="c_python_loop", batch=nroll, seconds=sec,
                         env_steps_per_s=nroll * steps_per_rollout / sec, rollouts_per_s=nroll / sec))
        print(f"C python loop + NumPy OSC: {nroll * steps_per_rollout / sec:10.0f} env-steps/s, {nroll / sec:.2f} rollouts/s")

        if args.defaults_batch > 0:
            cmd = [sys.executable, __file__, "--out", os.path.join(args.out, "xla_defaults"), "--only-mjx",
                   "--physics-only-batches", "--host-devices", "1",
                   "--batch-sizes", str(args.defaults_batch), "--horizon", str(args.defaults_horizon), "--repeats", "1"]
            envv = dict(os.environ, MJX_BALLCUP_XLA_DEFAULTS="1")
            envv["XLA_FLAGS"] = " ".join(p for p in envv.get("XLA_FLAGS", "").split()
                                         if p.split("=")[0] not in {f.split("=")[0] for f in _xla.CPU_FLAGS})
            subprocess.run(cmd, env=envv, check=True)
            with open(os.path.join(args.out, "xla_defaults", "rollouts_per_second.json")) as f:
                for r in json.load(f)["rows"]:
                    r["kind"] = "mjx_xla_defaults"
                    r["horizon"] = args.defaults_horizon
                    rows.append(r)
            same = dict(kind="mjx_flags_same_size")
            print("(XLA defaults row measured at batch", args.defaults_batch, "horizon", args.defaults_horizon, ")")
            cmd2 = cmd[:]
            cmd2[cmd2.index("--out") + 1] = os.path.join(args.out, "xla_flags")
            subprocess.run(cmd2, env=dict(os.environ), check=True)
            with open(os.path.join(args.out, "xla_flags", "rollouts_per_second.json")) as f:
                for r in json.load(f)["rows"]:
                    r.update(same, horizon=args.defaults_horizon)
                    rows.append(r)

    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "rollouts_per_second.json"), "w") as f:
        json.dump(dict(meta=meta, rows=rows), f, indent=1)
    print_table(meta, rows)


def print_table(meta, rows):
    base = next((r for r in rows if r["kind"] == "c_python_loop"), None)
    crol = next((r for r in rows if r["kind"] == "c_rollout"), None)
    print(f"\n{meta.get('cpu_model', meta['machine'])}, {meta['cpu_count']} cores, devices {meta['devices']}, "
          f"jax {meta['jax']}, mujoco {meta['mujoco']}, horizon {meta['horizon']} x {meta['control_dt']} s\n")
    print("| engine | batch | devices | compile s | env-steps/s | rollouts/s | x Python loop | x mujoco.rollout | XLA buffers MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = f"{r['env_steps_per_s'] / base['env_steps_per_s']:.1f}" if base else ""
        ratio_c = f"{r['env_steps_per_s'] / crol['env_steps_per_s']:.2f}" if crol else ""
        mem = f"{r['peak_bytes'] / 2**20:.0f}" if r.get("peak_bytes") else ""
        comp = f"{r['compile_s']:.1f}" if "compile_s" in r else ""
        print(f"| {r['kind']} | {r['batch']} | {r.get('devices', r.get('threads', 1))} | {comp} | {r['env_steps_per_s']:.0f} | {r['rollouts_per_s']:.2f} | "
              f"{ratio} | {ratio_c} | {mem} |")


if __name__ == "__main__":
    main()
