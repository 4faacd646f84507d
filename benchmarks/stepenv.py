"""The step-wise environment's steps per second against the episodic rollout's, on the same rollouts.

The learned coupling's episodic rollouts (one ``lax.scan`` over 200 control steps, vmapped over B starts); the same
episodic loop replaying their targets (a policy that reads the next target from a table: no primitive computed); and
the step-wise environment (``mjx_ballcup.stepenv``, ``"target"`` actions) replaying them: reset, then 200
``env.step`` calls in a ``lax.scan``, vmapped over the same starts. All compiled ahead, best of ``--repeats``, C
MuJoCo unless ``--backend mjx``, the three timed in interleaved rounds. Step-wise against the replaying loop is what
the environment's bookkeeping (its observation, reward and termination every step) costs; against the coupling's
loop, what a policy network would have to beat to run as fast as the primitive.

Writes ``<out>/stepenv.json`` and ``.md``. Example (about a minute):
  python benchmarks/stepenv.py --out benchmarks/results/stepenv
"""

from __future__ import annotations

import argparse
import dataclasses
import sys


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, nargs="+", default=[64, 256])
    p.add_argument("--backend", default="c", choices=["c", "mjx"])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import mujoco

    import mjx_ballcup as mb
    from mjx_ballcup import build, coupling, physics, rollout, stepenv
    from mjx_ballcup import env as env_lib
    from mjx_ballcup.bench import best_of, machine_meta, write_result
    from mjx_ballcup.types import EffectorTarget, Policy, Task

    cfg = mb.default_config()
    cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, backend=args.backend))
    env = stepenv.make_env(cfg, action="target", noise_scale=4.0)
    task = env.task
    coupled, params, _ = mb.load_policy("robust_learned")
    base = env_lib.make_task(task)
    # the targets (to replay) and the trajectory (so that no loop's physics is dead code)
    rec = Task(arm=base.arm, observe=base.observe,
               record=lambda obs, kin, target, tau, d: (target, base.record(obs, kin, target, tau, d)))
    ro = rollout.make_rollout(physics.make(args.backend, task, cfg.rollout.control_dt), rec,
                              coupling.make_policy(coupled, env_lib.external_variable), cfg.rollout)
    tp = env_lib.noise(4.0)
    home = jnp.asarray(task.cup_home_pos)
    table = Policy(init_fn=lambda p, o: jnp.int32(0),
                   step_fn=lambda i, o, p: (i + 1, EffectorTarget(p.pos[i], p.vel[i], p.acc[i])))
    ro_replay = rollout.make_rollout(physics.make(args.backend, task, cfg.rollout.control_dt), rec, table, cfg.rollout)

    @jax.jit
    def replayed(target, keys):
        return jax.vmap(lambda t, k: ro_replay(t, build.start(task, k, tp))[0])(target, keys)

    @jax.jit
    def episodic(params, keys):
        return jax.vmap(lambda k: ro(params, build.start(task, k, tp))[0])(keys)

    @jax.jit
    def stepwise(keys, acts):
        def one(key, a):
            s = env.reset(key)
            s, rewards = jax.lax.scan(lambda s, x: (lambda n: (n, n.reward))(env.step(s, x)), s, a)
            return rewards.sum()

        return jax.vmap(one)(keys, acts)

    rows = []
    for b in args.batch:
        keys = jax.random.split(jax.random.key(b), b)
        target, _ = episodic(params, keys)
        acts = jnp.concatenate([target.pos - home, target.vel, target.acc], axis=-1)
        steps = b * cfg.rollout.horizon
        fns = [lambda k=keys: episodic(params, k), lambda k=keys, t=target: replayed(t, k),
               lambda k=keys, a=acts: stepwise(k, a)]
        best = [float("inf")] * 3
        for _ in range(args.repeats):  # interleaved rounds: a drift of the machine's speed hits all three alike
            for i, fn in enumerate(fns):
                best[i] = min(best[i], best_of(lambda fn=fn: jax.block_until_ready(fn()), 1)[1])
        t_ep, t_rep, t_env = best
        row = dict(batch=b, episodic_s=t_ep, replayed_s=t_rep, env_s=t_env, episodic_steps_per_s=steps / t_ep,
                   replayed_steps_per_s=steps / t_rep, env_steps_per_s=steps / t_env, ratio_replayed=t_rep / t_env,
                   ratio=t_ep / t_env)
        rows.append(row)
        print(f"B={b}: episodic {steps / t_ep:,.0f} steps/s, replayed {steps / t_rep:,.0f}, step-wise "
              f"{steps / t_env:,.0f} steps/s ({row['ratio_replayed']:.2f}x the replayed loop)", flush=True)
    res = dict(meta=machine_meta(jax, mujoco, args), command=["python", "benchmarks/stepenv.py"]
               + (argv if argv is not None else sys.argv[1:]), rows=rows)
    lines = [f"the learned coupling's rollouts at 4x the paper's noise, 200 control steps; best of {args.repeats}", "",
             "| B | episodic, the coupling: control steps/s | episodic, replayed | step-wise, replayed | step-wise / "
             "episodic replayed | step-wise / the coupling |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['batch']} | {r['episodic_steps_per_s']:,.0f} | {r['replayed_steps_per_s']:,.0f} | "
              f"{r['env_steps_per_s']:,.0f} | {r['ratio_replayed']:.2f} | {r['ratio']:.2f} |" for r in rows]
    write_result(args.out, "stepenv", res, "The step-wise environment against the episodic rollout", lines,
                 f"{args.backend} physics")

if __name__ == "__main__":
    main()
