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
  xla_ynn_off, xla_eigen_single
                         the package's flags plus --xla_cpu_experimental_ynn_fusion_type= (no YNNPACK fusions), or
                         plus --xla_cpu_multi_thread_eigen=false (one Eigen thread per device; subprocesses)
The model's own cost (its constraint problem: 9 ball-cup contact pairs of condim 3 as pyramidal rows, the arm's 7
joint limits, the string's tendon limit, Newton with its line search), one change to the MJCF each:
  constraint_off         every constraint disabled (physically meaningless: only to size the constraint problem)
  condim1                frictionless contacts (1 row per contact instead of 4)
  arm_limits_off         the arm's joint limits removed (the string's tendon limit kept)
  capsule_walls          the cup's 8 box walls as 8 vertical capsules (MJX collides sphere-capsule in closed form,
                         sphere-box by its convex path); the box bottom kept
  tolerance_1e-3         the solver's tolerance 1e-3 instead of 1e-5 (the vmapped Newton loop stops when every
                         member has converged or after its iterations)
  timestep_5ms           a 5 ms physics step, 2 per control step, instead of 2 ms and 5
  condim1_limits_off_tol condim1, arm_limits_off and tolerance_1e-3 together
With --task-starts N (default 1000) every variant's coupled policy (--policy) also runs from N perturbed starts at
--task-noise times the paper's noise, and its successes are compared start by start with the same starts under
converged C MuJoCo (the shipped model, Newton 100 / 50, tolerance 1e-10: the row ``c_converged``); the row
``c_shipped`` is C MuJoCo at the shipped settings.

Writes ``<out>/optimisations.json`` and ``.md``. Example:
  python benchmarks/optimisations.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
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
    p.add_argument("--task-starts", type=int, default=1000,
                   help="perturbed starts of the task-level agreement (0: none)")
    p.add_argument("--task-noise", type=float, default=2.0, help="their noise, in multiples of the paper's")
    p.add_argument("--task-seed", type=int, default=None, help="default: mjx_ballcup.seeds.VALIDATION_SEED")
    p.add_argument("--policy", default=DEFAULT_POLICY, help="the coupled policy of the task-level agreement")
    p.add_argument("--append", action="store_true",
                   help="add the variants' rows to <out>/optimisations.json (same task-level settings; its reference "
                        "row reused)")
    p.add_argument("--table-only", action="store_true",
                   help="rewrite <out>/optimisations.md from <out>/optimisations.json, running nothing")
    p.add_argument("--single", default=None, help=argparse.SUPPRESS)  # run one variant, print JSON
    args = p.parse_args(argv)
    if min(args.batch, args.horizon, args.repeats, args.host_devices, args.subprocess_horizon) < 1:
        p.error("batch, horizon, repeats, host-devices, subprocess-horizon must be >= 1")
    if args.task_starts < 0 or not args.task_noise >= 0:
        p.error("task-starts and task-noise must be >= 0")
    if args.task_starts and not os.path.exists(args.policy):
        p.error(f"no policy file at {args.policy!r} for the task-level agreement (pass --policy, or --task-starts 0)")
    return args


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_POLICY = os.path.join(ROOT, "mjx_ballcup", "data", "policies", "reproduce_b_batched.npz")  # shipped


def _capsule_walls(xml: str) -> str:
    """Each box wall (half-sizes thickness/2 x width/2 x height/2 at radius R) as one vertical capsule whose inner
    side touches the same radius: radius = thickness, its axis at R - thickness/2 + radius, the wall's height."""
    out = []
    for line in xml.splitlines():
        m = re.search(r'size="([\d.]+) ([\d.]+) ([\d.]+)" pos="([-\d.]+) ([-\d.]+) ([\d.]+)"', line)
        if 'name="cup_wall' not in line or not m:
            out.append(line)
            continue
        half_t, _, half_h, x, y, z = (float(v) for v in m.groups())
        radial = (x**2 + y**2) ** 0.5
        r = 2 * half_t
        scale = (radial - half_t + r) / radial
        name = re.search(r'name="(cup_wall\d+)"', line).group(1)
        out.append(f'          <geom name="{name}" class="cup" type="capsule" mass="0.0125" '
                   f'size="{r:.4f} {half_h - r:.4f}" pos="{x * scale:.5f} {y * scale:.5f} {z:.4f}"/>')
    return "\n".join(out)


def _replace(old: str, new: str):
    def edit(xml: str) -> str:
        if old not in xml:
            raise ValueError(f"the model has no {old!r} to change")
        return xml.replace(old, new)

    return edit


MODEL_VARIANTS = {
    "constraint_off": _replace('<flag eulerdamp="disable"/>', '<flag eulerdamp="disable" constraint="disable"/>'),
    "condim1": lambda xml: _replace('condim="3" friction', 'condim="1" friction')(
        _replace('conaffinity="1" condim="3"', 'conaffinity="1" condim="1"')(xml)),
    "arm_limits_off": _replace('<joint damping="0.8" armature="0.02" limited="true"/>',
                               '<joint damping="0.8" armature="0.02" limited="false"/>'),
    "capsule_walls": _capsule_walls,
    "tolerance_1e-3": _replace('tolerance="1e-5"', 'tolerance="1e-3"'),
    "timestep_5ms": _replace('timestep="0.002"', 'timestep="0.005"'),
}
# the changes that kept the task's outcome on 99 % of the starts or more in benchmarks/results/mjx_tuning, together
MODEL_VARIANTS["condim1_limits_off_tol"] = lambda xml: MODEL_VARIANTS["condim1"](
    MODEL_VARIANTS["arm_limits_off"](MODEL_VARIANTS["tolerance_1e-3"](xml)))


def variant_xml(name: str, xml: str) -> str:
    """The shipped MJCF ``xml`` with variant ``name``'s change (unchanged for a variant that is not the model's)."""
    if name not in MODEL_VARIANTS:
        return xml
    new = MODEL_VARIANTS[name](xml)
    if new == xml:
        raise ValueError(f"variant {name} changed nothing in the model")
    return new


IN_PROCESS = [
    "baseline",
    "kinematics_twice",
    "unroll_2",
    "unroll_4",
    "donate",
    "newton_1_4",
    "newton_2_4",
    "newton_8_16",
    *MODEL_VARIANTS,
    "c_converged",
    "c_shipped",
]
C_ROWS = ("c_converged", "c_shipped")  # task-level rows only: C MuJoCo at converged and at the shipped settings
SUBPROCESS = {
    "xla_defaults": dict(flags=[], x64=False),
    "xla_fusion_only": dict(flags=["fusion"], x64=False),
    "xla_scheduler_only": dict(flags=["scheduler"], x64=False),
    "xla_package": dict(flags=None, x64=False),
    "float64": dict(flags=None, x64=True),
    "xla_ynn_off": dict(flags=None, x64=False, extra=["--xla_cpu_experimental_ynn_fusion_type="]),
    "xla_eigen_single": dict(flags=None, x64=False, extra=["--xla_cpu_multi_thread_eigen=false"]),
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

    from mjx_ballcup import build, coupling, dmp
    from mjx_ballcup import demonstration as demo_lib
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib

    solver = dict(newton_1_4=(1, 4), newton_2_4=(2, 4), newton_8_16=(8, 16)).get(name)
    if name in MODEL_VARIANTS:
        env = variant_env(env_lib, name)
    elif name == "c_converged":
        env = env_lib.load(solver_iterations=100, ls_iterations=50)
        env.mj_model.opt.tolerance = 1e-10  # the C backend reads the MjModel (the MJX twin is unused here)
    else:
        env = env_lib.load(solver_iterations=solver[0], ls_iterations=solver[1]) if solver else env_lib.load()
    if name in C_ROWS:
        return dict(variant=name, solver=[int(env.mj_model.opt.iterations), int(env.mj_model.opt.ls_iterations)],
                    tolerance=float(env.mj_model.opt.tolerance), **task_success(env, "c", args))
    coupled = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=91), num_coupling_kernels=11)
    weights, prim = build.imitate(coupled, demo_lib.load())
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
    row["timestep"] = env.timestep
    row["tolerance"] = float(env.mj_model.opt.tolerance)
    if args.task_starts:
        row.update(task_success(env, "mjx", args))
    return row


def variant_env(env_lib, name):
    """The task on the shipped MJCF with variant ``name``'s change (a file beside none: the MJCF includes nothing)."""
    with open(env_lib.load().xml_path) as f:
        xml = variant_xml(name, f.read())
    with tempfile.TemporaryDirectory(prefix=f"ballcup_{name}_") as folder:  # read once, at load
        path = os.path.join(folder, "ballcup.xml")
        with open(path, "w") as f:
            f.write(xml)
        return env_lib.BallCup(path)


def task_success(env, backend, args) -> dict:
    """The policy's success start by start from ``args.task_starts`` perturbed starts (the same starts for every
    variant) on ``backend``, with its seconds (compile included)."""
    import jax
    import numpy as np

    from mjx_ballcup import distributed, evaluation, policyfile
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib

    coupled, params, _ = policyfile.load_policy(args.policy)
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=200)
    n = args.task_starts
    padded = n + (-n) % len(jax.devices())
    ev = evaluation.make_evaluator(env, coupled, rcfg, sharding=rollout_lib.sharding_for(padded), backend=backend)
    keys = jax.random.split(jax.random.key(args.task_seed), padded)
    t0 = time.perf_counter()
    inputs = distributed.replicate((params, keys, env_lib.noise(args.task_noise)), rollout_lib.batch_sharding().mesh)
    sig = distributed.to_host(ev(*inputs))
    success = np.asarray(sig.success[:n], bool)
    return dict(task_success=[int(v) for v in success], task_diverged=int(np.sum(sig.diverged[:n])),
                task_seconds=time.perf_counter() - t0, task_noise=args.task_noise, task_seed=args.task_seed)


def main(argv=None):
    args = parse(argv)
    if args.task_seed is None:  # read here, not at parse: importing the package sets the XLA flags
        from mjx_ballcup import seeds

        args.task_seed = seeds.VALIDATION_SEED
    if args.single:
        print("ROW " + json.dumps(run_variant(args.single, args)))
        return 0
    if args.table_only:
        from mjx_ballcup.bench import write_markdown

        with open(os.path.join(args.out, "optimisations.json")) as f:
            saved = json.load(f)
        task = saved.get("task", {})
        args.task_noise, args.task_starts = task.get("noise_scale", args.task_noise), task.get("starts", 0)
        write_markdown(args.out, "optimisations", table(saved["rows"], args))
        return 0
    wanted = args.variants or IN_PROCESS + list(SUBPROCESS)
    unknown = [v for v in wanted if v not in IN_PROCESS and v not in SUBPROCESS]
    if unknown:
        print(f"error: unknown variants {unknown}; choose from {IN_PROCESS + list(SUBPROCESS)}", file=sys.stderr)
        return 2
    rows = []
    task = dict(policy=os.path.relpath(args.policy, ROOT), starts=args.task_starts, noise_scale=args.task_noise,
                seed=args.task_seed, horizon=200, reference="c_converged")
    saved_path = os.path.join(args.out, "optimisations.json")
    if args.append:  # more rows beside an earlier run's, its reference reused
        with open(saved_path) as f:
            saved = json.load(f)
        if saved.get("task") != task:
            print(f"error: {saved_path} was measured with the task-level settings {saved.get('task')}, not {task}",
                  file=sys.stderr)
            return 2
        rows = saved["rows"]
    if args.task_starts and "c_converged" not in wanted + [r["variant"] for r in rows]:
        wanted = ["c_converged", *wanted]  # the reference of every row's task-level agreement
    from mjx_ballcup import _xla

    for name in wanted:
        envv = dict(os.environ)
        cmd = [sys.executable, os.path.abspath(__file__), "--out", args.out, "--single", name,
               "--batch", str(args.batch), "--horizon", str(args.horizon), "--repeats", str(args.repeats),
               "--host-devices", str(args.host_devices), "--task-starts", str(args.task_starts),
               "--task-noise", str(args.task_noise), "--task-seed", str(args.task_seed), "--policy", args.policy]
        if name in SUBPROCESS:
            spec = SUBPROCESS[name]
            cmd[cmd.index("--single") + 1] = "baseline"
            cmd[cmd.index("--horizon") + 1] = str(args.subprocess_horizon)
            cmd[cmd.index("--repeats") + 1] = "1" if spec["flags"] is not None or spec["x64"] else str(args.repeats)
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
            if spec.get("extra"):
                envv["XLA_FLAGS"] = " ".join([*envv.get("XLA_FLAGS", "").split(), *spec["extra"]])
            if spec["x64"]:
                envv["JAX_ENABLE_X64"] = "1"
        # every variant in a fresh process: no jit cache or allocator state carries over
        res = subprocess.run(cmd, env=envv, capture_output=True, text=True)
        line = next((ln for ln in res.stdout.splitlines() if ln.startswith("ROW ")), None)
        if res.returncode != 0 or line is None:
            errs = [ln for ln in res.stderr.strip().splitlines() if "Error" in ln]
            row = dict(variant=name, failed=True,
                       error=errs[-1:] or res.stderr.strip().splitlines()[-1:] or ["no output"])
        else:
            row = json.loads(line[4:])
            row["variant"] = name
        rows.append(row)
        add_agreement(row, next((r for r in rows if r.get("variant") == "c_converged"), None))
        print(describe(row), flush=True)
    os.makedirs(args.out, exist_ok=True)
    from mjx_ballcup import provenance, runfolder
    from mjx_ballcup.bench import write_markdown

    model = dict(
        collision_pairs="ball x (cup bottom + 8 walls) = 9; arm, torso, floor collide with nothing",
        dofs="7 arm hinges + ball free joint (6)",
    )
    meta = provenance.meta([sys.executable, *sys.argv])
    runfolder.write_json(saved_path, dict(meta=meta, earlier_meta=saved["meta"], model=model, task=task, rows=rows)
                          if args.append else dict(meta=meta, model=model, task=task, rows=rows))
    write_markdown(args.out, "optimisations", table(rows, args))
    return 0


def add_agreement(row: dict, reference: dict | None) -> None:
    """The row's task-level numbers: its success rate and the share of starts whose outcome equals the reference's."""
    if row.get("failed") or "task_success" not in row:
        return
    mine = row["task_success"]
    row["task_success_rate"] = sum(mine) / len(mine)
    if reference is not None and not reference.get("failed") and row is not reference:
        ref = reference["task_success"]
        row["task_agreement"] = sum(a == b for a, b in zip(mine, ref, strict=True)) / len(ref)


def describe(row: dict) -> str:
    name = row["variant"]
    if row.get("failed"):
        return f"{name:20s} failed: {row['error']}"
    parts = []
    if "env_steps_per_s" in row:
        parts.append(f"B={row['batch']} T={row['horizon']}: compile {row['compile_s']:5.1f} s, "
                     f"{row['env_steps_per_s']:9.0f} env-steps/s")
    if "max_ball_diff_to_converged_c_m" in row:
        parts.append(f"ball vs converged C {row['max_ball_diff_to_converged_c_m']:.1e} m")
    if "task_success_rate" in row:
        agree = f", agrees with converged C on {100 * row['task_agreement']:.1f} %" if "task_agreement" in row else ""
        parts.append(f"task success {100 * row['task_success_rate']:.1f} %{agree}")
    return f"{name:20s} " + ", ".join(parts)


def table(rows: list[dict], args) -> list[str]:
    bases = [i for i, r in enumerate(rows) if r.get("variant") in ("baseline", "xla_package") and not r.get("failed")]
    noise = f"{args.task_noise:g}x"
    lines = [
        "| variant | batch | horizon | compile s | env-steps/s | rollouts/s | x the nearest baseline row (rollouts/s) "
        "| ball: MJX vs converged C, m | ball: C at the same solver settings vs converged C, m "
        f"| success at {noise}, {args.task_starts} starts | same outcome as converged C |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows):
        if r.get("failed"):
            lines.append(f"| {r['variant']} | failed: {r['error'][0][:80]} | | | | | | | | | |")
            continue
        success = f"{100 * r['task_success_rate']:.1f} %" if "task_success_rate" in r else ""
        agreement = f"{100 * r['task_agreement']:.1f} %" if "task_agreement" in r else ""
        if "env_steps_per_s" not in r:  # a C MuJoCo row: task level only
            lines.append(f"| {r['variant']} (C MuJoCo, Newton {r['solver'][0]} / {r['solver'][1]}, tolerance "
                         f"{r['tolerance']:g}) | | | | | | | | | {success} | {agreement} |")
            continue
        # against the baseline run nearest in time (the machine's speed drifts over a run): the same horizon
        near = [j for j in bases if rows[j]["horizon"] == r["horizon"]]
        b = rows[min(near, key=lambda j: (abs(j - i), j))] if near else None
        ratio = f"{r['rollouts_per_s'] / b['rollouts_per_s']:.2f}" if b else ""
        agree = f"{r['max_ball_diff_to_converged_c_m']:.1e}" if "max_ball_diff_to_converged_c_m" in r else ""
        agree_c = f"{r['c_same_settings_max_ball_diff_to_converged_c_m']:.1e}" if agree else ""
        lines.append(
            f"| {r['variant']} | {r['batch']} | {r['horizon']} | {r['compile_s']:.1f} | "
            f"{r['env_steps_per_s']:.0f} | {r['rollouts_per_s']:.1f} | {ratio} | {agree} | {agree_c} | {success} | "
            f"{agreement} |"
        )
    return lines


if __name__ == "__main__":
    sys.exit(main())
