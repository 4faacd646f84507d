"""One measured change at a time on the hot path: the closed loop at one batch, before and after.

Each variant changes one thing against the package's settings (``baseline``) and is timed in this same
run (B rollouts of the coupled DMP + OSC + physics, sharded over the host devices):
  kinematics_twice       a full mjx.step after the OSC's own kinematics (the package reuses them)
  unroll_2, unroll_4     lax.scan unroll of the control loop
  donate                 the batch's initial state donated to the jitted call
  newton_I_L             Newton solver iterations / line-search iterations (the package: 4 / 8), each
                         with its agreement against converged C MuJoCo (100 / 50, tolerance 1e-10) on
                         the ball-in-cup contact scenario of tests/test_env.py (500 steps, same torques)
  xla_defaults, xla_fusion_only, xla_scheduler_only
                         XLA CPU flags (subprocesses): none of the package's, only
                         --xla_cpu_use_fusion_emitters=false, only the scheduler flag
  float64                jax_enable_x64 (a subprocess), to show what float32 buys
The model's collision pairs are already only ball x cup (9 pairs, contype/conaffinity), the arm has
7 DOFs and the ball its free joint; these are listed in the JSON, not varied.

Writes ``<out>/optimisations.json`` and ``.md``. Example:
  python benchmarks/optimisations.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--horizon", type=int, default=200)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--host-devices", type=int, default=2)
    p.add_argument("--variants", nargs="+", default=None, help="subset of variants (default: all)")
    p.add_argument(
        "--subprocess-horizon",
        type=int,
        default=50,
        help="horizon of the XLA-flag and float64 subprocess rows (the defaults are slow)",
    )
    p.add_argument("--single", default=None, help=argparse.SUPPRESS)  # run one variant, print JSON
    args = p.parse_args(argv)
    if min(args.batch, args.horizon, args.repeats, args.host_devices, args.subprocess_horizon) < 1:
        p.error("batch, horizon, repeats, host-devices, subprocess-horizon must be >= 1")
    return args


IN_PROCESS = [
    "baseline",
    "kinematics_twice",
    "unroll_2",
    "unroll_4",
    "donate",
    "newton_1_4",
    "newton_2_4",
    "newton_8_16",
]
SUBPROCESS = {
    "xla_defaults": dict(flags=[], x64=False),
    "xla_fusion_only": dict(flags=["fusion"], x64=False),
    "xla_scheduler_only": dict(flags=["scheduler"], x64=False),
    "xla_package": dict(flags=None, x64=False),
    "float64": dict(flags=None, x64=True),
}


def contact_agreement(mujoco, np, jax, env, steps=500):
    """Ball in the cup, arm moving, ``steps`` physics steps with the torques of a converged C run (100 / 50
    iterations, tolerance 1e-10). Returns (max |ball_MJX - ball_C converged|, max |ball_C at the env's
    solver settings - ball_C converged|): the second says how much of the first is the solver setting
    itself rather than MJX."""
    from mjx_ballcup.physics.mjx import mjx

    qpos, qvel = env.nominal_qpos.copy(), env.nominal_qvel.copy()
    qpos[env.ball_qpos : env.ball_qpos + 3] = env.cup_home_pos + np.array([0.012, -0.008, 0.05])
    qvel[env.ball_dof : env.ball_dof + 3] = [0.2, 0.1, -0.3]
    home = env.arm_home.astype(np.float64)

    def c_run(model, ctrls=None):
        d = mujoco.MjData(model)
        d.qpos[:], d.qvel[:] = qpos, qvel
        out_ctrl, ball = [], []
        for i in range(steps):
            mujoco.mj_step1(model, d)
            if ctrls is None:
                q_des = home + np.array([0.3, 0.2, 0.3, -0.4, 0.3, 0.2, 0.2]) * np.sin(2 * np.pi * i / steps)
                tau = d.qfrc_bias[:7] + 200.0 * (q_des - d.qpos[:7]) - 20.0 * d.qvel[:7]
                tau = np.clip(tau, -env.torque_limit, env.torque_limit)
            else:
                tau = ctrls[i]
            d.ctrl[:] = tau
            out_ctrl.append(np.array(tau))
            mujoco.mj_step2(model, d)
            ball.append(d.qpos[env.ball_qpos : env.ball_qpos + 3].copy())
        return np.array(out_ctrl), np.array(ball)

    m_ref = mujoco.MjModel.from_xml_path(env.xml_path)
    m_ref.opt.iterations, m_ref.opt.ls_iterations, m_ref.opt.tolerance = 100, 50, 1e-10
    ctrls, ball_ref = c_run(m_ref)
    _, ball_c_same = c_run(env.mj_model, ctrls)
    d0 = mujoco.MjData(env.mj_model)
    d0.qpos[:], d0.qvel[:] = qpos, qvel

    def body(dd, u):
        dd = mjx.step(env.mjx_model, dd.replace(ctrl=u))
        return dd, dd.qpos[env.ball_qpos : env.ball_qpos + 3]

    scan = jax.jit(lambda dd, us: jax.lax.scan(body, dd, us))
    _, ball_x = scan(mjx.put_data(env.mj_model, d0), jax.numpy.asarray(ctrls, "float32"))
    return float(np.max(np.abs(np.asarray(ball_x) - ball_ref))), float(np.max(np.abs(ball_c_same - ball_ref)))


def run_variant(name, args):
    from mjx_ballcup import _xla

    if args.host_devices > 1:
        _xla.set_host_device_count(args.host_devices)
    import jax
    import mujoco
    import numpy as np

    from mjx_ballcup import coupling, dmp, experiment
    from mjx_ballcup import demonstration as demo_lib
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib

    solver = dict(newton_1_4=(1, 4), newton_2_4=(2, 4), newton_8_16=(8, 16)).get(name)
    env = env_lib.load(solver_iterations=solver[0], ls_iterations=solver[1]) if solver else env_lib.load()
    coupled = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=91), num_coupling_kernels=11)
    weights, prim = experiment.imitate(coupled, demo_lib.load())
    params = coupling.PolicyParams(coupling.hand_tuned(coupled, prim, weights.w), prim)
    rcfg = rollout_lib.RolloutConfig(
        control_dt=coupled.control_dt,
        horizon=args.horizon,
        unroll={"unroll_2": 2, "unroll_4": 4}.get(name, 1),
    )
    ro = env_lib.make_rollout(env, coupling.make_policy(coupled, env_lib.external_variable), rcfg, backend="mjx",
                              reuse_kinematics=name != "kinematics_twice")

    def single(d):
        traj, _ = ro(params, d)
        return env_lib.signals(env, traj).ret + traj.cup_pos[-1].sum()

    b = args.batch
    n = min(args.host_devices, len(jax.devices()))
    n = n if b % n == 0 else 1
    shard = rollout_lib.batch_sharding(n)
    task = env_lib.noise(1.0)
    make = jax.jit(
        lambda k: jax.vmap(lambda kk: env_lib.reset(kk, env, task))(jax.random.split(k, b)), out_shardings=shard
    )
    fn = jax.jit(
        lambda d: rollout_lib.map_batch(single, d, sharding=shard).sum(),
        donate_argnums=(0,) if name == "donate" else (),
    )
    data = make(jax.random.key(1))
    t0 = time.perf_counter()
    compiled = fn.lower(data).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(args.repeats + 1):
        data = make(jax.random.key(1))  # fresh (a donated input is consumed)
        jax.block_until_ready(data)
        t0 = time.perf_counter()
        value = jax.block_until_ready(compiled(data))
        if i:
            times.append(time.perf_counter() - t0)
    sec = min(times)
    row = dict(
        variant=name,
        batch=b,
        horizon=args.horizon,
        devices=n,
        compile_s=compile_s,
        seconds=sec,
        env_steps_per_s=b * args.horizon * round(rcfg.control_dt / env.timestep) / sec,
        rollouts_per_s=b / sec,
        checksum=float(value),
        x64=bool(jax.config.jax_enable_x64),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        solver=[int(env.mj_model.opt.iterations), int(env.mj_model.opt.ls_iterations)],
    )
    if name.startswith("newton") or name == "baseline":
        mjx_diff, c_diff = contact_agreement(mujoco, np, jax, env)
        row["max_ball_diff_to_converged_c_m"] = mjx_diff
        row["c_same_settings_max_ball_diff_to_converged_c_m"] = c_diff
    try:
        ma = compiled.memory_analysis()
        row["xla_bytes"] = int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    except Exception:  # noqa: BLE001
        pass
    return row


def main(argv=None):
    args = parse(argv)
    if args.single:
        print("ROW " + json.dumps(run_variant(args.single, args)))
        return 0
    wanted = args.variants or IN_PROCESS + list(SUBPROCESS)
    unknown = [v for v in wanted if v not in IN_PROCESS and v not in SUBPROCESS]
    if unknown:
        print(f"error: unknown variants {unknown}; choose from {IN_PROCESS + list(SUBPROCESS)}", file=sys.stderr)
        return 2
    from mjx_ballcup import _xla

    rows = []
    for name in wanted:
        envv = dict(os.environ)
        cmd = [
            sys.executable,
            os.path.abspath(__file__),
            "--out",
            args.out,
            "--single",
            name,
            "--batch",
            str(args.batch),
            "--horizon",
            str(args.horizon),
            "--repeats",
            str(args.repeats),
            "--host-devices",
            str(args.host_devices),
        ]
        if name in SUBPROCESS:
            spec = SUBPROCESS[name]
            cmd[cmd.index("--single") + 1] = "baseline"
            cmd[cmd.index("--horizon") + 1] = str(args.subprocess_horizon)
            cmd[cmd.index("--repeats") + 1] = "1"
            if spec["flags"] is not None:
                envv["MJX_BALLCUP_XLA_DEFAULTS"] = "1"
                keep = [
                    p
                    for p in envv.get("XLA_FLAGS", "").split()
                    if p.split("=")[0] not in {f.split("=")[0] for f in _xla.CPU_FLAGS}
                ]
                chosen = [
                    f
                    for f in _xla.CPU_FLAGS
                    if ("fusion" in f and "fusion" in spec["flags"])
                    or ("scheduler" in f and "scheduler" in spec["flags"])
                ]
                envv["XLA_FLAGS"] = " ".join(keep + chosen)
            if spec["x64"]:
                envv["JAX_ENABLE_X64"] = "1"
        # every variant in a fresh process: no jit cache or allocator state carries over
        res = subprocess.run(cmd, env=envv, capture_output=True, text=True)
        line = next((ln for ln in res.stdout.splitlines() if ln.startswith("ROW ")), None)
        if res.returncode != 0 or line is None:
            errs = [ln for ln in res.stderr.strip().splitlines() if "Error" in ln]
            row = dict(variant=name, failed=True, error=errs[-1:] or res.stderr.strip().splitlines()[-1:] or ["no output"])
        else:
            row = json.loads(line[4:])
            row["variant"] = name
        rows.append(row)
        if row.get("failed"):
            print(f"{name:20s} failed: {row['error']}", flush=True)
        else:
            extra = (
                f", ball vs converged C {row['max_ball_diff_to_converged_c_m']:.1e} m"
                if "max_ball_diff_to_converged_c_m" in row
                else ""
            )
            print(
                f"{name:20s} B={row['batch']} T={row['horizon']}: compile {row['compile_s']:5.1f} s, "
                f"{row['env_steps_per_s']:9.0f} env-steps/s{extra}",
                flush=True,
            )
    os.makedirs(args.out, exist_ok=True)
    from mjx_ballcup.bench import write_markdown

    model = dict(
        collision_pairs="ball x (cup bottom + 8 walls) = 9; arm, torso, floor collide with nothing",
        dofs="7 arm hinges + ball free joint (6)",
    )
    with open(os.path.join(args.out, "optimisations.json"), "w") as f:
        json.dump(dict(model=model, rows=rows), f, indent=1)
    base = {r["horizon"]: r for r in rows if r.get("variant") in ("baseline", "xla_package") and not r.get("failed")}
    lines = [
        "| variant | batch | horizon | compile s | env-steps/s | x baseline (same horizon) | ball: MJX vs converged C, m "
        "| ball: C at the same solver settings vs converged C, m |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.get("failed"):
            lines.append(f"| {r['variant']} | failed: {r['error'][0][:80]} | | | | | | |")
            continue
        b = base.get(r["horizon"])
        ratio = f"{r['env_steps_per_s'] / b['env_steps_per_s']:.2f}" if b else ""
        agree = f"{r['max_ball_diff_to_converged_c_m']:.1e}" if "max_ball_diff_to_converged_c_m" in r else ""
        agree_c = f"{r['c_same_settings_max_ball_diff_to_converged_c_m']:.1e}" if agree else ""
        lines.append(
            f"| {r['variant']} | {r['batch']} | {r['horizon']} | {r['compile_s']:.1f} | "
            f"{r['env_steps_per_s']:.0f} | {ratio} | {agree} | {agree_c} |"
        )
    write_markdown(args.out, "optimisations", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
