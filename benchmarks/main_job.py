"""The main job against its physics floor, side by side in one run.

Runs ``mjx-ballcup learn`` (default configuration, or the flags after ``--``) in a fresh process twice, with an empty
JAX compilation cache and then with the cache the first run wrote, and reads each run's own timings (summary.json:
per phase its compile and wall seconds, the evaluation's seconds). The floor is C MuJoCo alone on the same work:
each part's rollouts (phase (a) and (b): iterations x (samples x starts + the mean's starts); the evaluation:
couplings x levels x starts) times the physics steps of a rollout, at the open-loop rate of ``mujoco.rollout`` on
all cores replaying the torques the learned coupling applies at that part's batch size and start noise (the same
trajectories, contacts and solver work, without JAX), measured before and after the two runs (this VM's speed
drifts; the mean is the floor, both are written). Prints and writes the table: per part its wall, its floor and
their ratio, and the whole job's.

Writes ``<out>/main_job.json`` and ``.md``. Example (about 5 min here, nothing else on the cores):
  python benchmarks/main_job.py --out benchmarks/results/main_job
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile


def one_run(out: str, cache: str, flags: list[str]) -> dict:
    from mjx_ballcup.bench import learn_in_fresh_process

    wall, printed = learn_in_fresh_process(out, cache, flags)
    with open(os.path.join(out, "summary.json")) as f:
        summary = json.load(f)
    # the run folder is a temporary one: its path is printed as OUT (no machine's path in the committed JSON)
    printed = printed.replace(out, "OUT")
    return dict(process_wall_s=wall, printed=printed.strip().splitlines()[-2:], phase_a=summary["phase_a"],
                phase_b=summary["phase_b"], evaluation_s=summary["evaluation"]["seconds"])


def floor_rate(env, coupled, params, horizon: int, batch: int, noise: float, repeats: int) -> float:
    """Physics steps per second of ``mujoco.rollout`` on all cores replaying the learned coupling's torques from
    ``batch`` starts at ``noise`` x the paper's stds."""
    import jax
    import mujoco
    from mujoco import rollout as mj_rollout

    from mjx_ballcup import build
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib
    from mjx_ballcup.bench import best_of, open_loop_inputs
    from mjx_ballcup.physics import c as c_physics

    cfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=horizon)
    sub = round(cfg.control_dt / env.timestep)
    keys = jax.random.split(jax.random.key(7), batch)
    d0 = jax.vmap(lambda k: env_lib.reset(k, env, env_lib.noise(noise)))(keys)
    torque = jax.jit(lambda d: rollout_lib.map_batch(
        lambda x: build.policy_rollout(env, coupled, cfg, "c")(params, x)[0].torque, d))(d0)
    init, ctrl = open_loop_inputs(env.mj_model, d0, torque, sub)
    threads = c_physics.default_threads()
    pool = mj_rollout.Rollout(nthread=threads)
    datas = [mujoco.MjData(env.mj_model) for _ in range(threads)]
    _, best = best_of(lambda: pool.rollout(env.mj_model, datas, init, ctrl), repeats)
    pool.close()
    return batch * horizon * sub / best


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--repeats", type=int, default=3, help="open-loop timings per batch size (best of)")
    p.add_argument("flags", nargs="*", help="more learn flags (after --)")
    args = p.parse_args(argv)

    import jax
    import mujoco

    from mjx_ballcup import cli, policyfile
    from mjx_ballcup import env as env_lib
    from mjx_ballcup.bench import LEARNED_POLICY, machine_meta, write_markdown

    cfg = cli.config_from_args(cli.build_parser().parse_args(["learn", "--out", "x", *args.flags]))
    env = env_lib.load(cfg.task.xml)
    coupled, params, _ = policyfile.load_policy(LEARNED_POLICY)
    sub = round(cfg.rollout.control_dt / env.timestep)
    steps = cfg.rollout.horizon * sub  # physics steps per rollout
    parts = {}
    for name, phase in (("phase_a", cfg.phase_a), ("phase_b", cfg.phase_b)):
        batch = phase.samples * phase.conditions + (phase.eval_conditions or phase.conditions)
        parts[name] = dict(batch=batch, rollouts=phase.iterations * batch, noise=phase.noise_scale)
    n_eval = len(cfg.evaluation.couplings) * len(cfg.evaluation.noise_scales) * cfg.evaluation.num
    parts["evaluation"] = dict(batch=cfg.evaluation.num, rollouts=n_eval,
                               noise=float(max(cfg.evaluation.noise_scales)))

    def floors(when):
        for part in parts.values():
            part.setdefault("floor_rates", {})[when] = floor_rate(env, coupled, params, cfg.rollout.horizon,
                                                                  part["batch"], part["noise"], args.repeats)

    floors("before")  # the floor before and after the two runs: this VM's speed drifts, the mean is used
    with tempfile.TemporaryDirectory() as tmp:
        cache = os.path.join(tmp, "jax")
        runs = {name: one_run(os.path.join(tmp, name), cache, args.flags) for name in ("cold", "warm")}
    floors("after")
    for part in parts.values():
        part["physics_steps"] = part["rollouts"] * steps
        part["floor_rate"] = sum(part["floor_rates"].values()) / 2
        part["floor_s"] = part["physics_steps"] / part["floor_rate"]
    floor = sum(p["floor_s"] for p in parts.values())
    table = []
    for name, run in runs.items():
        walls = dict(phase_a=run["phase_a"]["wall_s"], phase_b=run["phase_b"]["wall_s"],
                     evaluation=run["evaluation_s"])
        compile_s = run["phase_a"]["compile_s"] + run["phase_b"]["compile_s"]
        for part, wall in walls.items():
            table.append(dict(run=name, part=part, wall_s=wall, floor_s=parts[part]["floor_s"],
                              ratio=wall / parts[part]["floor_s"]))
        table.append(dict(run=name, part="phases' compile", wall_s=compile_s, floor_s=0.0, ratio=None))
        table.append(dict(run=name, part="whole job (process)", wall_s=run["process_wall_s"], floor_s=floor,
                          ratio=run["process_wall_s"] / floor))
    os.makedirs(args.out, exist_ok=True)
    res = dict(meta=machine_meta(jax, mujoco, args), command=["python", "benchmarks/main_job.py"]
               + (argv if argv is not None else sys.argv[1:]), steps_per_rollout=steps, parts=parts, runs=runs,
               table=table)
    with open(os.path.join(args.out, "main_job.json"), "w") as f:
        json.dump(res, f, indent=1)
    m = res["meta"]
    lines = [f"# The main job against its physics floor ({m.get('cpu_model', '?')}, {m.get('cpu_count')} cores, "
             f"commit {m.get('git_commit', '?')})", "",
             "| part | batch | rollouts | physics steps | floor rate (steps/s): before, after the runs | floor s |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {k} | {v['batch']} | {v['rollouts']} | {v['physics_steps']:,} | {v['floor_rates']['before']:,.0f}, "
              f"{v['floor_rates']['after']:,.0f} | {v['floor_s']:.1f} |" for k, v in parts.items()]
    lines += ["", "| run | part | wall s | floor s | wall / floor |", "|---|---|---|---|---|"]
    ratio = lambda r: "" if r["ratio"] is None else f"{r['ratio']:.2f}x"  # noqa: E731
    lines += [f"| {r['run']} | {r['part']} | {r['wall_s']:.1f} | {r['floor_s']:.1f} | {ratio(r)} |" for r in table]
    write_markdown(args.out, "main_job", lines)


if __name__ == "__main__":
    main()
