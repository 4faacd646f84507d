"""Command line: ``mjx-ballcup <command> ...`` or ``python -m mjx_ballcup <command> ...``.

Commands:
  learn       the paper's pipeline (imitation, phase a, phase b, held-out evaluation) into a run folder;
              every setting of the configuration is a flag (--phase-b.samples 8), --config FILE and
              --preset NAME give the starting point
  sweep       a study: settings of a grid (--grid FIELD=V1,V2) x seeds, learned as few programs as the grid
              allows, evaluated on test starts, stored row by row, reported (report.md, table.json, figures)
  report      regenerate a study's report from its stored rows
  evaluate    success rates of a saved policy over held-out perturbed starts, with 95 % intervals
  plot        learning curves of every metrics.csv in a run folder
  rollout     a batched closed-loop rollout of a fixed policy (OSC + physics) over perturbed starts
  make-demo   make the teacher demonstration (kinematic cup, cross-entropy search, 120 Hz capture)

Bad input (flags, files, configs) gives one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from mjx_ballcup.cli_flags import (
    HelpFormatter,
    add_backend_flag,
    add_config_flags,
    finite_float,
    nonneg_float,
    nonneg_int,
    positive_int,
    whole_number,
)


def build_parser() -> argparse.ArgumentParser:
    from mjx_ballcup import seeds
    from mjx_ballcup.config import COUPLINGS, EvaluationConfig

    p = argparse.ArgumentParser(prog="mjx-ballcup", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    from mjx_ballcup import __version__
    from mjx_ballcup.config import PRESETS

    presets = f"named configuration: {', '.join(PRESETS)}"

    p.add_argument("--version", action="version", version=f"mjx-ballcup {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    learn = sub.add_parser("learn", help="the paper's pipeline into a run folder",
                           formatter_class=HelpFormatter)
    learn.add_argument("--out", required=True, help="run folder")
    learn.add_argument("--config", default=None, help="a config.json to start from (e.g. a run folder's)")
    learn.add_argument("--preset", default=None, help=presets)
    learn.add_argument("--phase", choices=["a", "b", "both"], default="both",
                       help="the phases to run (b: from the run folder's phase_a/policy.npz)")
    learn.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoints")
    learn.add_argument("--checkpoint-every", type=positive_int, default=10, help="iterations between checkpoints")
    learn.add_argument("--host-devices", type=positive_int, default=None,
                       help="XLA CPU devices to shard over (default: one per core, at most 8; one per process "
                            "with --num-processes and C MuJoCo, whose physics runs on native threads)")
    dist = learn.add_argument_group("several processes (jax.distributed; every process runs the same command)")
    dist.add_argument("--num-processes", type=positive_int, default=1,
                      help="processes in the run (on one or several machines); process k > 0 writes OUT/process_k")
    dist.add_argument("--process-id", type=int, default=0, help="this process's index, 0 .. NUM_PROCESSES - 1")
    dist.add_argument("--coordinator", default=None, help="host:port of process 0 (reachable from every process)")
    learn.set_defaults(config_flags=add_config_flags(learn))

    sw = sub.add_parser("sweep", help="a study over a grid of settings and seeds, with its report",
                        formatter_class=HelpFormatter)
    sw.add_argument("--out", required=True, help="the study's folder (its store, report and runs/)")
    sw.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2,...",
                    help="a setting and its values (repeat for a product); tuple components joined by ':' "
                         "(0:300:15); one number for a per-group field (a strategy's sigma) scales the base config's")
    sw.add_argument("--value", action="append", nargs="+", default=[], metavar="NAME [FIELD=V ...]",
                    help="a named value instead of a grid (repeat: the first is the reference), e.g. --value zero "
                         "primitive.coupling_init=zero phase_b.strategy.sigma=0:300:15")
    sw.add_argument("--start", default=None, metavar="POLICY",
                    help="phase (b) starts from this policy file or shipped policy (phase (a) not run)")
    sw.add_argument("--phases", choices=["a", "both"], default="both", help="a: phase (a) only")
    sw.add_argument("--points", type=positive_int, nargs="+", default=[], metavar="N",
                    help="phase (b) iterations at which each seed's mean policy is also evaluated (a held-out curve)")
    sw.add_argument("--name", default="sweep", help="the study's name (a key of its rows)")
    sw.add_argument("--checkpoint-every", type=positive_int, default=10,
                    help="iterations between a program's checkpoints (a rerun after a kill continues from the last)")
    sw.add_argument("--config", default=None, help="a config.json to start from")
    sw.add_argument("--preset", default=None, help=presets)
    sw.add_argument("--host-devices", type=positive_int, default=None)
    sw.set_defaults(config_flags=add_config_flags(sw))

    rp = sub.add_parser("report", help="regenerate a study's report (or a tune-then-test folder's) from its store")
    rp.add_argument("folder", help="the study's folder (written by sweep)")

    vd = sub.add_parser("video", help="a policy catching the ball, as a GIF and an image strip (offscreen, EGL or "
                        "OSMesa; skipped with a note where neither renders)", formatter_class=HelpFormatter)
    vd.add_argument("--policy", required=True, help="a policy.npz written by learn, or a shipped policy's name")
    vd.add_argument("--out", required=True, help="folder for NAME.gif, NAME_strip.png and NAME.json")
    vd.add_argument("--name", default="catch", help="the files' name")
    vd.add_argument("--coupling", choices=list(COUPLINGS), default="learned", help="the policy's own coupling, or "
                    "its w with another (as evaluate's rows)")
    vd.add_argument("--noise-scale", type=nonneg_float, default=1.0, help="multiple of the paper's start stds")
    vd.add_argument("--seed", type=whole_number, default=seeds.TEST_SEED, help="the seed of the perturbed starts")
    vd.add_argument("--start-index", type=nonneg_int, default=0, help="which of the seed's starts")
    vd.add_argument("--horizon", type=positive_int, default=200, help="control steps (100 Hz)")
    vd.add_argument("--every", type=positive_int, default=2, help="render every k-th control step (100 / k fps)")
    vd.add_argument("--width", type=positive_int, default=480)
    vd.add_argument("--height", type=positive_int, default=360)
    vd.add_argument("--gl", choices=["auto", "egl", "osmesa"], default="auto", help="the OpenGL platform")
    vd.add_argument("--backend", choices=["auto", "mjx", "c"], default="auto", help="the rollout's physics")

    ev = sub.add_parser("evaluate", help="success rates of a saved policy",
                        formatter_class=HelpFormatter)
    ev.add_argument("--policy", required=True, help="a policy.npz written by learn, or a shipped policy's name "
                    "(robust_learned, robust_tuned_pd, reproduce_a_hand, ...)")
    ev.add_argument("--out", required=True, help="folder for eval.json and meta.json")
    ev.add_argument("--num", type=positive_int, default=1000, help="held-out starts per row")
    ev.add_argument("--noise-scale", type=nonneg_float, nargs="+", default=[1.0, 2.0],
                    help="multiples of the paper's training stds")
    ev.add_argument("--coupling", choices=list(COUPLINGS), nargs="+",
                    default=list(EvaluationConfig().couplings),
                    help="rows: the policy's w with no coupling, the PD coupling with the first-guess gains (kp 20, "
                         "kd 4), with the tuned gains (mjx_ballcup.config.TUNED_PD) or with the --hand-* gains "
                         "(hand), or its own coupling (learned)")
    ev.add_argument("--seed", type=int, default=seeds.TEST_SEED,
                    help=f"held-out seed (test starts; {seeds.VALIDATION_SEED}: the validation starts)")
    ev.add_argument("--horizon", type=positive_int, default=200)
    ev.add_argument("--preset", default=None, help=f"the task settings of a {presets} (realistic: a camera and a "
                    "drawn model); --task.* flags over them")
    add_backend_flag(ev)
    ev.add_argument("--hand-kp", type=finite_float, nargs="+", default=[20.0],
                    help="the hand rows' PD position gain: one for x and y, or three (x y z)")
    ev.add_argument("--hand-kd", type=finite_float, nargs="+", default=[4.0], help="its velocity gain (one or three)")
    ev.add_argument("--hand-t-on", type=nonneg_float, default=0.0, help="its onset, s")
    ev.add_argument("--host-devices", type=positive_int, default=None)
    ev.set_defaults(task_flags=add_config_flags(ev, only="task.", skip=("task.backend", "task.demonstration")))

    pl = sub.add_parser("plot", help="learning curves of every metrics.csv in a run folder")
    pl.add_argument("--run", required=True)

    r = sub.add_parser("rollout", help="batched closed-loop rollout of a fixed policy",
                       formatter_class=HelpFormatter)
    r.add_argument("--out", required=True, help="run folder (created)")
    r.add_argument("--batch", type=positive_int, default=64, help="number of perturbed initial conditions")
    r.add_argument("--horizon", type=positive_int, default=200, help="control steps at 100 Hz (200 = 2 s)")
    r.add_argument("--noise-scale", type=nonneg_float, default=1.0, help="multiple of the paper's training stds")
    r.add_argument("--policy", choices=["circle", "hold"], default="circle")
    r.add_argument("--seed", type=int, default=0)
    add_backend_flag(r)
    r.add_argument("--host-devices", type=positive_int, default=None)

    d = sub.add_parser("make-demo", help="make the teacher demonstration",
                       formatter_class=HelpFormatter)
    d.add_argument("--out", required=True, help="the .npz to write")
    d.add_argument("--iterations", type=positive_int, default=15)
    d.add_argument("--population", type=positive_int, default=400)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--miss-range", type=nonneg_float, nargs=2, default=[0.06, 0.10], metavar=("MIN", "MAX"),
                   help="how far (m) from the cup's centre the teacher's ball comes down (a near miss)")
    return p


def config_from_args(args):
    """The Config of a ``learn`` command line: --config or --preset, then every given flag."""
    from mjx_ballcup import config as config_lib

    if args.config and args.preset:
        raise config_lib.ConfigError("give --config or --preset, not both")
    cfg = config_lib.load(args.config) if args.config else config_lib.preset(args.preset or "default")
    changes = {path: getattr(args, dest) for dest, path in args.config_flags.items() if hasattr(args, dest)}
    return config_lib.override(cfg, changes) if changes else cfg


def _backend_of(args):
    """The physics a ``learn`` command line names, None where its config is bad (the caller reports it)."""
    from mjx_ballcup.config import ConfigError

    try:
        return config_from_args(args).task.backend
    except ConfigError:
        return None


def task_from_args(args):
    """The TaskConfig of an ``evaluate`` command line: its --task.* flags over the defaults (or --preset's task), the
    physics --backend."""
    from mjx_ballcup import config as config_lib

    changes = {path: getattr(args, dest) for dest, path in args.task_flags.items() if hasattr(args, dest)}
    base = config_lib.preset(args.preset) if getattr(args, "preset", None) else config_lib.Config()
    return config_lib.override(base, {"task.backend": args.backend} | changes).task


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import mjx_ballcup

    if args.command in ("learn", "sweep", "evaluate", "rollout"):
        devices = args.host_devices
        if getattr(args, "num_processes", 1) > 1 and devices is None and _backend_of(args) in ("c", "auto"):
            devices = 1  # C MuJoCo over processes: one JAX device each (its physics on native threads)
        try:
            mjx_ballcup.setup_host_devices(devices)
        except RuntimeError:
            if args.host_devices:  # asked for explicitly: it must hold
                raise
    if getattr(args, "num_processes", 1) > 1 or getattr(args, "coordinator", None) or getattr(args, "process_id", 0):
        from mjx_ballcup import distributed
        from mjx_ballcup.config import ConfigError

        try:
            # what one process can tell alone is refused before it waits for the others: a bad config, C MuJoCo
            # on several devices per process (it would run the whole program in each)
            if (args.command == "learn" and config_from_args(args).task.backend == "c"
                    and args.host_devices not in (None, 1) and args.num_processes > 1):
                raise ConfigError(f"task.backend c splits over the {args.num_processes} processes with one JAX device "
                                  f"per process (its physics runs on native threads): --host-devices 1, not "
                                  f"{args.host_devices}")
            distributed.initialize(args.coordinator, args.num_processes, args.process_id)
        except (distributed.DistributedError, ConfigError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    handlers = {"rollout": cmd_rollout, "make-demo": cmd_make_demo, "learn": cmd_learn, "evaluate": cmd_evaluate,
                "plot": cmd_plot, "sweep": cmd_sweep, "report": cmd_report, "video": cmd_video}
    import errno
    import signal

    def terminate(signum, frame):  # SIGTERM as SIGINT: the run folder records the interruption, exit 143
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        return handlers[args.command](args)
    except KeyboardInterrupt as exc:
        name = str(exc) or "SIGINT"
        print(f"error: interrupted ({name}); a run folder's checkpoints keep its progress (learn --resume, or the "
              "same sweep again, continues)", file=sys.stderr)
        return 143 if name == "SIGTERM" else 130
    except OSError as exc:
        if isinstance(exc, (FileNotFoundError, NotADirectoryError, FileExistsError)):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM):
            raise
        print(f"error: {exc.strerror}: {exc.filename or exc}", file=sys.stderr)  # a full disk, a read-only folder
        return 2
    except (ValueError, RuntimeError) as exc:
        from mjx_ballcup.config import ConfigError
        from mjx_ballcup.distributed import DistributedError
        from mjx_ballcup.env import ModelError
        from mjx_ballcup.imitation import DemonstrationError
        from mjx_ballcup.policyfile import PolicyFileError
        from mjx_ballcup.runfolder import RunFolderError
        from mjx_ballcup.store import StoreError
        from mjx_ballcup.train import CheckpointError

        if isinstance(exc, (DemonstrationError, PolicyFileError, CheckpointError, ConfigError, RunFolderError,
                            StoreError, ModelError, DistributedError)):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)


def cmd_learn(args) -> int:
    from mjx_ballcup import pipeline

    cfg = config_from_args(args)
    result = pipeline.run(cfg, args.out, phases=args.phase, resume=args.resume,
                          checkpoint_every=args.checkpoint_every, log=lambda s: print(s, flush=True),
                          command=_command())
    ev = result.summary.get("evaluation", {}).get("learned")
    if ev:
        print("learned coupling, held-out success: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in ev.items()))
    return 0


def _command() -> list[str]:
    return ["mjx-ballcup"] + (sys.argv[1:] if sys.argv[0].endswith("mjx-ballcup") else [])


def cmd_sweep(args) -> int:
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import study, study_values

    if bool(args.grid) == bool(args.value):
        raise config_lib.ConfigError("sweep: give --grid FIELD=V1,V2 (a product) or --value NAME FIELD=V ... "
                                     "(named values), one of the two")
    res = study.sweep(config_from_args(args), study_values.parse_grid(args.grid) if args.grid else None,
                      values=study_values.parse_values(args.value) if args.value else None, out=args.out,
                      name=args.name, start=args.start, phases=args.phases, points=args.points,
                      checkpoint_every=args.checkpoint_every, log=lambda s: print(s, flush=True), command=_command())
    print(f"wrote {os.path.join(res.out, 'report.md')}: {len(res.table['cells'])} cells, "
          f"{len(res.table['comparisons'])} comparisons")
    return 0


def cmd_video(args) -> int:
    from mjx_ballcup import render  # imports no mujoco: the video chooses the OpenGL platform first

    render.video(args.policy, args.out, name=args.name, which=args.coupling, noise_scale=args.noise_scale,
                 seed=args.seed, start_index=args.start_index, horizon=args.horizon, every=args.every,
                 width=args.width, height=args.height, gl=args.gl, physics=args.backend)
    return 0


def cmd_report(args) -> int:
    from mjx_ballcup import conditions, report, selection

    if selection.is_selection(args.folder):  # a tune-then-test folder: its studies, the choice and report.md
        selection.write_report(args.folder)
    elif conditions.is_conditions(args.folder):  # a policy under task conditions
        conditions.write(args.folder)
    else:
        report.write(args.folder)
    return 0


def cmd_make_demo(args) -> int:
    from mjx_ballcup import demonstration as demo_lib

    demo = demo_lib.make(args.out, iterations=args.iterations, population=args.population, seed=args.seed,
                         miss_range=tuple(args.miss_range), command="mjx-ballcup " + " ".join(sys.argv[1:]))
    print(f"wrote {args.out}; ball in cup with the kinematic cup: {demo.meta['ball_in_cup']}")
    return 0


def _gain(values, flag):
    if len(values) not in (1, 3):
        from mjx_ballcup.config import ConfigError

        raise ConfigError(f"{flag} takes one number (x and y) or three (x y z), got {len(values)}")
    return values[0] if len(values) == 1 else tuple(values)


def cmd_evaluate(args) -> int:
    from mjx_ballcup import build, evaluation, physics, policyfile, provenance, runfolder
    from mjx_ballcup import config as config_lib

    build.check_evaluation_fits(args.num)  # before the folder is made
    args.backend = physics.resolve(args.backend)  # written into eval.json as the physics it stands for
    args.policy = policyfile.resolve(args.policy)  # a shipped policy's name: its file
    # before the work; not a run's or a study's folder (a study's store: rows.jsonl, earlier also store.json)
    runfolder.check_writable(args.out, refuse=("config.json", "status.json", "rows.jsonl", "store.json"))
    gains = dict(kp=_gain(args.hand_kp, "--hand-kp"), kd=_gain(args.hand_kd, "--hand-kd"), t_on=args.hand_t_on)
    task = task_from_args(args)
    rows = evaluation.evaluate(args.policy, noise_scales=args.noise_scale, num=args.num, seed=args.seed,
                               couplings=args.coupling, horizon=args.horizon, backend=args.backend, gains=gains,
                               task=task)
    runfolder.write_json(os.path.join(args.out, "eval.json"),
                          dict(policy=os.path.relpath(os.path.abspath(args.policy), os.path.abspath(args.out)),
                               seed=args.seed, backend=args.backend, rows=rows)
                          | (dict(hand_gains=gains) if "hand" in args.coupling else {})
                          | (dict(task=config_lib.to_dict(task)) if task != config_lib.TaskConfig(backend=args.backend)
                             else {}))
    provenance.write_meta(args.out)
    return 0


def cmd_plot(args) -> int:
    from mjx_ballcup import figures

    if not os.path.isdir(args.run):
        print(f"error: no run folder at {args.run!r}", file=sys.stderr)
        return 2
    made = figures.run_folder_curves(args.run)
    if not made:
        print(f"error: no metrics.csv under {args.run!r}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(made))
    return 0


def cmd_rollout(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_ballcup import env as env_lib
    from mjx_ballcup import provenance, runfolder
    from mjx_ballcup import rollout as rollout_lib

    if os.path.exists(args.out) and not os.path.isdir(args.out):
        print(f"error: --out {args.out!r} is a file, not a folder", file=sys.stderr)
        return 2
    if args.horizon < 2:
        print("error: --horizon must be at least 2", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    env = env_lib.load()
    cfg = rollout_lib.RolloutConfig(horizon=args.horizon)
    policy = env_lib.circle_policy(env, 0.05, 1.0) if args.policy == "circle" else env_lib.hold_policy(env)
    params = jnp.ones((args.batch,)) if args.policy == "circle" else jnp.zeros((args.batch, 3))
    keys = jax.random.split(jax.random.key(args.seed), args.batch)
    data = jax.vmap(lambda k: env_lib.reset(k, env, env_lib.noise(args.noise_scale)))(keys)
    from mjx_ballcup import physics

    args.backend = physics.resolve(args.backend)
    ndev = len(jax.devices())
    ndev = ndev if args.batch % ndev == 0 and physics.shardable(args.backend) else 1
    data, params = jax.device_put((data, params), rollout_lib.batch_sharding(ndev))
    ro = env_lib.make_rollout(env, policy, cfg, backend=args.backend)

    def single(p, d):
        traj, _ = ro(p, d)
        return traj, env_lib.signals(env, traj)

    def run(p, d):
        return rollout_lib.map_batch(single, p, d, sharding=rollout_lib.batch_sharding(ndev))

    print(f"{env}\nrollout: {args.batch} x {cfg.duration:.2f} s, policy {args.policy}, noise "
          f"{env_lib.describe_noise(args.noise_scale)}, {ndev} device(s), physics {args.backend}", flush=True)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(params, data).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj, sig = jax.block_until_ready(compiled(params, data))
    t_run = time.perf_counter() - t0
    steps = args.batch * args.horizon * round(cfg.control_dt / env.timestep)
    err = np.linalg.norm(np.asarray(traj.target_pos) - np.asarray(traj.cup_pos), axis=-1)
    tilt = np.degrees(np.arccos(np.clip(np.asarray(traj.cup_rot)[..., 2, 2], -1, 1)))
    summary = dict(command="rollout", batch=args.batch, horizon=args.horizon, duration_s=cfg.duration,
                   policy=args.policy, noise_scale=args.noise_scale, seed=args.seed, devices=ndev, backend=args.backend,
                   compile_s=t_compile, run_s=t_run, env_steps_per_s=steps / t_run,
                   rollouts_per_s=args.batch / t_run, mean_return=float(jnp.mean(sig.ret)),
                   success_rate=float(jnp.mean(sig.success)), diverged=int(jnp.sum(sig.diverged)),
                   tracking_error_rms_m=float(np.sqrt(np.mean(err**2))), cup_tilt_max_deg=float(tilt.max()))
    print(f"compiled in {t_compile:.1f} s; ran in {t_run:.2f} s: {summary['env_steps_per_s']:.0f} env-steps/s, "
          f"{summary['rollouts_per_s']:.1f} rollouts/s")
    print(f"mean return {summary['mean_return']:.3g}, success {100 * summary['success_rate']:.1f} %, "
          f"diverged {summary['diverged']}, cup tracking RMS {1e3 * summary['tracking_error_rms_m']:.2f} mm, "
          f"max tilt {summary['cup_tilt_max_deg']:.2f} deg")
    runfolder.write_json(os.path.join(args.out, "summary.json"), summary)
    provenance.write_meta(args.out)
    np.savez_compressed(os.path.join(args.out, "trajectories.npz"),
                        **{k: np.asarray(v) for k, v in traj._asdict().items() if v is not None},
                        ret=np.asarray(sig.ret), success=np.asarray(sig.success))
    from mjx_ballcup import figures

    figures.paths(os.path.join(args.out, "paths.png"), traj, title=f"{args.batch} rollouts, policy {args.policy}")
    print(f"wrote {args.out}/summary.json, meta.json, trajectories.npz, paths.png")
    return 0
