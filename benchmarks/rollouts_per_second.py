"""Rollout throughput: MJX against C MuJoCo, physics alone and the full closed loop, side by side.

Rows, all for the shipped model (every row records its batch, horizon and devices):
  mjx_physics         mjx.step alone (constant gravity-holding torques), batch 1 .. 4096, sharded over the
                      host devices
  c_rollout           C MuJoCo ``mujoco.rollout`` on all cores, the same model, torques, batch and steps
  mjx_closed_loop     the coupled DMP (91 kernels, 11 coupling kernels, hand-tuned gains, from the shipped
                      demonstration) + OSC + physics, perturbed starts, batch 1 .. 1024
  numpy_closed_loop   the plain reference (benchmarks/reference.py): a Python loop over C MuJoCo with the
                      same coupled DMP and OSC in NumPy, one rollout at a time; its cup and ball paths are
                      compared with MJX's on the same starts (``agreement`` in the JSON)
  mjx_horizon         the closed loop at one batch for several horizons (how time grows with the horizon)
  mjx_xla_defaults    MJX at one small batch with XLA's default CPU flags (a subprocess), next to
  mjx_flags_same_size the same run with the flags of mjx_ballcup/_xla.py

Writes ``<out>/rollouts_per_second.json``, ``.md`` (table) and ``.png`` (curves). Example:
  python benchmarks/rollouts_per_second.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="run folder for the JSON, table and plot")
    p.add_argument(
        "--batch-sizes", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1024], help="closed-loop batch sizes"
    )
    p.add_argument("--physics-batch-sizes", type=int, nargs="*", default=[1, 4, 16, 64, 256, 1024, 4096])
    p.add_argument("--horizon", type=int, default=200, help="closed loop: control steps (100 Hz); 200 = 2 s")
    p.add_argument(
        "--physics-horizon",
        type=int,
        default=100,
        help="physics rows: control steps' worth of physics (x5 physics steps of 2 ms)",
    )
    p.add_argument(
        "--horizons",
        type=int,
        nargs="*",
        default=[25, 50, 100, 200, 400],
        help="closed-loop horizons for the mjx_horizon rows",
    )
    p.add_argument("--horizon-batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument(
        "--host-devices",
        type=int,
        default=2,
        help="XLA CPU devices to shard the batch over (a batch not divisible by it runs on one)",
    )
    p.add_argument("--python-loop-rollouts", type=int, default=4)
    p.add_argument("--defaults-batch", type=int, default=16, help="batch for the XLA-defaults row (0: skip)")
    p.add_argument("--defaults-horizon", type=int, default=20)
    p.add_argument("--only-mjx", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--from-json", default=None, help="only rewrite the table and plot from an earlier JSON")
    args = p.parse_args(argv)
    sizes = args.batch_sizes + args.physics_batch_sizes + args.horizons + [args.horizon_batch]
    if any(b < 1 for b in sizes):
        p.error(f"batch sizes and horizons must be >= 1, got {sizes}")
    if args.horizon < 2 or args.physics_horizon < 1 or args.repeats < 1 or args.host_devices < 1:
        p.error("horizon must be >= 2, physics-horizon, repeats and host-devices >= 1")
    return args


def main(argv=None):
    args = parse(argv)
    if args.from_json:
        with open(args.from_json) as f:
            data = json.load(f)
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "rollouts_per_second.md"), "w") as f:
            f.write(table(data["meta"], data["rows"]))
        plot(os.path.join(args.out, "rollouts_per_second.png"), data["rows"])
        print(table(data["meta"], data["rows"]))
        return 0
    from mjx_ballcup import _xla

    if args.host_devices > 1:
        _xla.set_host_device_count(args.host_devices)
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    import mjx_ballcup  # noqa: F401  (XLA flags before jax)
    from mjx_ballcup import bench, build, coupling, dmp, osc, reference
    from mjx_ballcup import demonstration as demo_lib
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib
    from mjx_ballcup.physics.mjx import mjx


    env = env_lib.load()
    meta = bench.machine_meta(jax, mujoco, args)
    meta.update(
        solver=dict(iterations=int(env.mj_model.opt.iterations), ls_iterations=int(env.mj_model.opt.ls_iterations)),
        sim_dt=env.timestep,
    )
    rows = []
    ndev_all = min(args.host_devices, len(jax.devices()))

    def shard_for(b):
        n = ndev_all if b % ndev_all == 0 else 1
        return n, rollout_lib.batch_sharding(n)

    def add(row):
        rows.append(row)
        print(
            f"{row['kind']:18s} B={row['batch']:5d} T={row['horizon']:4d} on {row['devices']} device(s): "
            f"compile {row.get('compile_s') or 0:6.1f} s, {row['seconds']:8.3f} s, "
            f"{row['env_steps_per_s']:10.0f} env-steps/s, {row['rollouts_per_s']:8.2f} rollouts/s",
            flush=True,
        )

    sub = round(rollout_lib.RolloutConfig().control_dt / env.timestep)
    m_c = env.mj_model
    d_hold = mujoco.MjData(m_c)
    d_hold.qpos[:] = env.nominal_qpos
    mujoco.mj_forward(m_c, d_hold)
    hold = np.asarray(d_hold.qfrc_bias[:7] - d_hold.qfrc_passive[:7])  # gravity-holding torques

    # ---- physics only: MJX against mujoco.rollout, same batch, steps, torques
    steps = args.physics_horizon * sub
    hold_j = jnp.asarray(hold, jnp.float32)

    def physics_single(data):
        d = data.replace(ctrl=hold_j)
        d = jax.lax.fori_loop(0, steps, lambda i, x: mjx.step(env.mjx_model, x), d)
        return d.qpos

    from mujoco import rollout as c_rollout

    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(m_c) for _ in range(nthread)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros(mujoco.mj_stateSize(m_c, spec))
    for b in args.physics_batch_sizes:
        n, shard = shard_for(b)
        data = jax.device_put(jax.vmap(lambda k: env_lib.reset(k, env))(jax.random.split(jax.random.key(0), b)), shard)
        fn = lambda d, shard=shard: rollout_lib.map_batch(physics_single, d, sharding=shard)  # noqa: E731
        c_s, sec, qpos_mjx, mem = bench.time_compiled(jax, fn, (data,), args.repeats)
        add(
            dict(
                kind="mjx_physics",
                batch=b,
                horizon=args.physics_horizon,
                devices=n,
                compile_s=c_s,
                seconds=sec,
                env_steps_per_s=b * steps / sec,
                rollouts_per_s=b / sec,
                xla_bytes=mem,
            )
        )
        if args.only_mjx:
            continue
        init = np.zeros((b, state0.size))
        dc = mujoco.MjData(m_c)
        qpos0, qvel0 = np.asarray(data.qpos, np.float64), np.asarray(data.qvel, np.float64)
        for i in range(b):
            dc.qpos[:], dc.qvel[:], dc.time = qpos0[i], qvel0[i], 0.0
            mujoco.mj_getState(m_c, dc, init[i], spec)
        ctrl = np.tile(hold, (b, steps, 1))
        c_rollout.rollout(m_c, datas, init[:1], ctrl[:1])  # warm-up
        best = np.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            st, _ = c_rollout.rollout(m_c, datas, init, ctrl)
            best = min(best, time.perf_counter() - t0)
        qpos_c = st[:, -1, 1 : 1 + m_c.nq]
        add(
            dict(
                kind="c_rollout",
                batch=b,
                horizon=args.physics_horizon,
                devices=nthread,
                seconds=best,
                env_steps_per_s=b * steps / best,
                rollouts_per_s=b / best,
                max_qpos_diff_to_mjx=float(np.max(np.abs(qpos_c - np.asarray(qpos_mjx)))),
            )
        )

    # ---- the closed loop with the coupled DMP
    coupled = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=91), num_coupling_kernels=11)
    weights, prim = build.imitate(coupled, demo_lib.load())
    params = coupling.PolicyParams(coupling.hand_tuned(coupled, prim, weights.w), prim)
    task = env_lib.noise(1.0)

    measured = {}

    def closed_loop(b, horizon):
        if (b, horizon) in measured:  # the same program was timed already in this run
            return measured[(b, horizon)]
        rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=horizon)
        ro = build.policy_rollout(env, coupled, rcfg, "mjx")  # the MJX closed loop (the C one: c_backend.py)

        def single(d):
            traj, _ = ro(params, d)
            return traj.cup_pos, traj.ball_pos, env_lib.signals(env, traj).success

        n, shard = shard_for(b)
        data = jax.vmap(lambda k: env_lib.reset(k, env, task))(jax.random.split(jax.random.key(1), b))
        data = jax.device_put(data, shard)
        fn = lambda d, shard=shard: rollout_lib.map_batch(single, d, sharding=shard)  # noqa: E731
        c_s, sec, out, mem = bench.time_compiled(jax, fn, (data,), args.repeats)
        row = dict(
            batch=b,
            horizon=horizon,
            devices=n,
            compile_s=c_s,
            seconds=sec,
            env_steps_per_s=b * horizon * sub / sec,
            rollouts_per_s=b / sec,
            xla_bytes=mem,
        )
        measured[(b, horizon)] = (row, data, jax.device_get(out))
        return measured[(b, horizon)]

    first_big = None
    for b in args.batch_sizes:
        row, data, out = closed_loop(b, args.horizon)
        add(dict(kind="mjx_closed_loop", **row))
        if first_big is None and b >= args.python_loop_rollouts:
            first_big = (data, out)

    if not args.only_mjx and args.python_loop_rollouts > 0 and first_big is not None:
        data, (cup_m, ball_m, succ_m) = first_big
        ref = reference.CoupledPrimitiveNP(coupled, params)
        gains = osc.OSCGains()
        k = args.python_loop_rollouts
        qpos0, qvel0 = np.asarray(data.qpos, np.float64), np.asarray(data.qvel, np.float64)
        t0 = time.perf_counter()
        results = [
            reference.coupled_rollout(env, ref, qpos0[i], qvel0[i], args.horizon, sub, gains) for i in range(k)
        ]
        sec = time.perf_counter() - t0
        cup_diff = max(float(np.max(np.abs(c - cup_m[i]))) for i, (c, _) in enumerate(results))
        ball_diff = max(float(np.max(np.abs(bl - ball_m[i]))) for i, (_, bl) in enumerate(results))
        half = args.horizon // 2
        cup_diff_half = max(float(np.max(np.abs(c[:half] - cup_m[i][:half]))) for i, (c, _) in enumerate(results))
        add(
            dict(
                kind="numpy_closed_loop",
                batch=k,
                horizon=args.horizon,
                devices=1,
                seconds=sec,
                env_steps_per_s=k * args.horizon * sub / sec,
                rollouts_per_s=k / sec,
                agreement=dict(
                    max_cup_diff_m=cup_diff,
                    max_ball_diff_m=ball_diff,
                    max_cup_diff_first_half_m=cup_diff_half,
                    rollouts=k,
                ),
            )
        )
        print(
            f"  NumPy/C vs MJX on the same {k} starts: cup max diff {cup_diff * 1e3:.3f} mm (first half "
            f"{cup_diff_half * 1e3:.3f} mm), ball max diff {ball_diff * 1e3:.3f} mm",
            flush=True,
        )

    for h in args.horizons:
        row, _, _ = closed_loop(args.horizon_batch, h)
        add(dict(kind="mjx_horizon", **row))

    if not args.only_mjx and args.defaults_batch > 0:
        for kind, defaults in (("mjx_xla_defaults", True), ("mjx_flags_same_size", False)):
            folder = os.path.join(args.out, "xla_defaults" if defaults else "xla_flags")
            cmd = [
                sys.executable,
                os.path.abspath(__file__),
                "--out",
                folder,
                "--only-mjx",
                "--physics-batch-sizes",
                "--horizons",
                "--host-devices",
                "1",
                "--batch-sizes",
                str(args.defaults_batch),
                "--horizon",
                str(args.defaults_horizon),
                "--repeats",
                "1",
            ]
            envv = dict(os.environ)
            if defaults:
                envv["MJX_BALLCUP_XLA_DEFAULTS"] = "1"
                envv["XLA_FLAGS"] = " ".join(
                    p
                    for p in envv.get("XLA_FLAGS", "").split()
                    if p.split("=")[0] not in {f.split("=")[0] for f in _xla.CPU_FLAGS}
                )
            subprocess.run(cmd, env=envv, check=True)
            with open(os.path.join(folder, "rollouts_per_second.json")) as f:
                for r in json.load(f)["rows"]:
                    r["kind"] = kind
                    rows.append(r)

    meta["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "rollouts_per_second.json"), "w") as f:
        json.dump(dict(meta=meta, rows=rows), f, indent=1)
    with open(os.path.join(args.out, "rollouts_per_second.md"), "w") as f:
        f.write(table(meta, rows))
    if not args.only_mjx:
        plot(os.path.join(args.out, "rollouts_per_second.png"), rows)
    print("\n" + table(meta, rows))
    return 0


def table(meta, rows) -> str:
    """Markdown: one line per row, with the ratios the issue asks for (measured in this same run)."""
    py = next((r for r in rows if r["kind"] == "numpy_closed_loop"), None)
    crol = {r["batch"]: r for r in rows if r["kind"] == "c_rollout"}
    out = [
        f"{meta.get('cpu_model', meta['machine'])}, {meta['cpu_count']} cores, devices {meta['devices']}, "
        f"jax {meta['jax']}, mujoco {meta['mujoco']}, solver {meta.get('solver')}, XLA_FLAGS `{meta['xla_flags']}`",
        "",
        "| engine | batch | horizon (control steps) | devices | compile s | env-steps/s | rollouts/s | "
        "x NumPy loop (closed loop, per env-step) | x mujoco.rollout (same batch) | XLA buffers MB |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        closed = r["kind"] in ("mjx_closed_loop", "mjx_horizon", "numpy_closed_loop")
        ratio = (
            f"{r['env_steps_per_s'] / py['env_steps_per_s']:.1f}"
            if (py and closed)
            else ""
        )
        c = crol.get(r["batch"]) if r["kind"] == "mjx_physics" else None
        ratio_c = f"{r['env_steps_per_s'] / c['env_steps_per_s']:.2f}" if c else ""
        mem = f"{r['xla_bytes'] / 2**20:.0f}" if r.get("xla_bytes") else ""
        comp = f"{r['compile_s']:.1f}" if r.get("compile_s") else ""
        out.append(
            f"| {r['kind']} | {r['batch']} | {r['horizon']} | {r['devices']} | {comp} | "
            f"{r['env_steps_per_s']:.0f} | {r['rollouts_per_s']:.2f} | {ratio} | {ratio_c} | {mem} |"
        )
    if py:
        a = py["agreement"]
        out += [
            "",
            f"NumPy/C reference vs MJX on the same {a['rollouts']} perturbed starts: cup path max difference "
            f"{a['max_cup_diff_m'] * 1e3:.3f} mm (first half of the horizon {a['max_cup_diff_first_half_m'] * 1e3:.3f} mm), "
            f"ball {a['max_ball_diff_m'] * 1e3:.3f} mm.",
        ]
    out.append(f"Peak RSS of the benchmark process: {meta.get('peak_rss_mb', 0):.0f} MB.")
    return "\n".join(out) + "\n"


def plot(path, rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.2))
    for kind, style in (("mjx_physics", "C0o-"), ("c_rollout", "C1s-"), ("mjx_closed_loop", "C2^-")):
        rr = [r for r in rows if r["kind"] == kind]
        if rr:
            ax[0].loglog([r["batch"] for r in rr], [r["env_steps_per_s"] for r in rr], style, label=kind)
    py = next((r for r in rows if r["kind"] == "numpy_closed_loop"), None)
    if py:
        ax[0].axhline(py["env_steps_per_s"], color="C3", ls="--", label="numpy_closed_loop (one rollout at a time)")
    ax[0].set(xlabel="batch (rollouts)", ylabel="env-steps/s (2 ms physics steps)", title="throughput against batch")
    ax[0].legend(fontsize=8)
    rr = [r for r in rows if r["kind"] == "mjx_horizon"]
    if rr:
        ax[1].plot(
            [r["horizon"] for r in rr],
            [r["seconds"] for r in rr],
            "C2o-",
            label=f"MJX closed loop, batch {rr[0]['batch']}",
        )
        ax[1].set(xlabel="horizon (control steps of 10 ms)", ylabel="s per batch", title="time against horizon")
        ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
