"""What an uncertain model costs: the learned coupling's held-out rollouts per second on drawn models (each rollout
its own string, ball and damping, ``mjx_ballcup.uncertainty``) against the same rollouts on the nominal model, and
the same drawn models with a torque noise of std 0 (a draw at every control step that changes nothing: what leaving
``task.torque_noise`` unset saves).

The compiled evaluator of each (``mjx_ballcup.evaluation.make_evaluator``, ``uncertain`` or not) on the same B
starts at 4x the paper's noise, the realistic preset's model stds (string 5 mm, ball 5 %, damping 20 %), compiled
ahead, best of ``--repeats`` in interleaved rounds, C MuJoCo unless ``--backend mjx``. On C MuJoCo a drawn model is a
copy of the model per instance in the native engine, its numbers written once per rollout.

Writes ``<out>/uncertainty.json`` and ``.md``. Example (about a minute):
  python benchmarks/uncertainty.py --out benchmarks/results/uncertainty
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, nargs="+", default=[256, 1024])
    p.add_argument("--backend", default="c", choices=["c", "mjx"])
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    if min(args.batch) < 1 or args.repeats < 1:
        p.error("--batch sizes and --repeats must be >= 1")

    import jax
    import mujoco

    import mjx_ballcup as mb
    from mjx_ballcup import config, evaluation, rollout
    from mjx_ballcup import env as env_lib
    from mjx_ballcup.bench import best_of, machine_meta, write_result

    mb.setup_host_devices()
    coupled, params, _ = mb.load_policy("robust_learned")
    env = env_lib.load()
    model = config.Config(task=config.TaskConfig(**{k: v for k, v in config.REALISTIC.items()
                                                    if k in ("string_length_std", "ball_mass_std", "damping_std")}))
    drawn = model.model_params()
    rows = []
    for b in args.batch:
        keys = evaluation.start_keys(b, 7, padded=True)
        fns = []
        for mp in (None, drawn, drawn._replace(torque=0.0)):
            ev = evaluation.make_evaluator(env, coupled, rollout.RolloutConfig(), backend=args.backend,
                                           sharding=rollout.sharding_for(keys.shape[0]), uncertain=mp is not None)
            task = env_lib.noise(4.0, model=mp)
            fns.append(lambda ev=ev, task=task, keys=keys: jax.block_until_ready(ev(params, keys, task)))
            fns[-1]()  # compiled ahead
        best = [float("inf")] * 3
        for _ in range(args.repeats):  # interleaved rounds: a drift of the machine's speed hits both alike
            for i, fn in enumerate(fns):
                best[i] = min(best[i], best_of(fn, 1)[1])
        n = keys.shape[0]
        row = dict(batch=n, nominal_s=best[0], drawn_s=best[1], drawn_torque0_s=best[2],
                   nominal_rollouts_per_s=n / best[0], drawn_rollouts_per_s=n / best[1],
                   drawn_torque0_rollouts_per_s=n / best[2], ratio=best[0] / best[1], ratio_torque0=best[0] / best[2])
        rows.append(row)
        print(f"B={n}: nominal {n / best[0]:,.0f} rollouts/s, drawn models {n / best[1]:,.0f} rollouts/s "
              f"({row['ratio']:.2f}x), with a torque noise of 0 {n / best[2]:,.0f} ({row['ratio_torque0']:.2f}x)",
              flush=True)
    res = dict(meta=machine_meta(jax, mujoco, args), command=["python", "benchmarks/uncertainty.py"]
               + (argv if argv is not None else sys.argv[1:]), model=drawn._asdict(), rows=rows)
    lines = ["the learned coupling at 4x the paper's noise, 2 s rollouts; string 5 mm, ball 5 %, damping 20 %; best of "
             f"{args.repeats}", "", "| B | nominal: rollouts/s | drawn models: rollouts/s | drawn / nominal | "
             "drawn, torque noise 0: rollouts/s | its / nominal |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['batch']} | {r['nominal_rollouts_per_s']:,.0f} | {r['drawn_rollouts_per_s']:,.0f} | "
              f"{r['ratio']:.2f} | {r['drawn_torque0_rollouts_per_s']:,.0f} | {r['ratio_torque0']:.2f} |"
              for r in rows]
    write_result(args.out, "uncertainty", res, "Held-out rollouts on drawn models against the nominal model", lines,
                 f"{args.backend} physics")

if __name__ == "__main__":
    main()
