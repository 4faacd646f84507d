"""PPO (Brax) on the step-wise Ball-in-a-Cup against PoWER's learned coupling and the tuned PD: held-out success
against environment (control) steps and wall-clock, one study of ``mjx_ballcup.rl_study``.

PPO learns from scratch on the main job's task (the cup's acceleration as its action, 4x the paper's start noise);
PoWER's learned coupling starts from a demonstration and the tuned PD and learns with ``rl_study.power_steps`` control
steps (about 1M). The settings are brax's PPO arguments: MuJoCo Playground's for its BallInCup (learning rate 1e-3,
entropy cost 1e-2, discounting 0.95, reward scaling 10, normalised observations) at this CPU's sizes (256
environments and a batch of 256 where Playground has 2048 and 1024, unrolls of 20 instead of 30, 4 minibatches and 4
updates per batch instead of 32 and 16), and one change at a time from it.

  tune     every setting, one seed, on validation starts (the choice is made there)
  final    --setting NAME with fresh seeds on test starts (the report's rows)
  report   report.md, table.json, curves.png regenerated from the store

  python experiments/ppo.py tune --out runs/ppo_tune --steps 4000000
  python experiments/ppo.py final --out results/ppo --setting shaped --seeds 5 --steps 100000000
  python experiments/ppo.py report --out results/ppo

Measured here: PPO runs at about 5-7k env steps/s on 2 cores (C MuJoCo physics, the networks' updates), so 100x
PoWER's budget (about 97M steps) is about 5 hours per seed on this machine.
"""

from __future__ import annotations

import argparse
import sys

from mjx_ballcup.seeds import TEST_SEED, VALIDATION_SEED

BASE = dict(num_envs=256, batch_size=256, unroll_length=20, num_minibatches=4, num_updates_per_batch=4,
            learning_rate=1e-3, entropy_cost=1e-2, discounting=0.95, reward_scaling=10.0, normalize_observations=True)
# (PPO keyword arguments, environment settings) per name
SETTINGS = {
    "shaped": (BASE, dict(reward="shaped")),
    "shaped_gamma0.99": (BASE | dict(discounting=0.99), dict(reward="shaped")),
    "shaped_lr3e-4": (BASE | dict(learning_rate=3e-4), dict(reward="shaped")),
    "paper": (BASE, dict(reward="paper")),
}
LEVELS = (1.0, 2.0, 3.0, 4.0, 5.0)
FINAL_SEEDS = 200  # the final runs' first seed: no tuning run used it (tuning: seed 0)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["tune", "final", "report"])
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=4_000_000, help="env steps per run")
    p.add_argument("--setting", nargs="+", choices=sorted(SETTINGS), help="settings (tune: all by default)")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--num", type=int, default=200, help="held-out starts per level and point")
    p.add_argument("--evals", type=int, default=11, help="points of the curve (the first before any update)")
    args = p.parse_args(argv)
    from mjx_ballcup import rl_study

    if args.stage == "report":
        rl_study.write_report(args.out)
        return 0
    names = args.setting or (sorted(SETTINGS) if args.stage == "tune" else None)
    if not names:
        p.error("final needs --setting NAME (the one tuning chose)")
    envs = {SETTINGS[n][1]["reward"] for n in names}
    if len(envs) > 1:
        p.error("one study folder holds one environment: run the paper-reward and shaped settings apart")
    first = 0 if args.stage == "tune" else FINAL_SEEDS
    rl_study.run(args.out, settings={n: SETTINGS[n][0] for n in names}, seeds=range(first, first + args.seeds),
                 steps=args.steps, levels=LEVELS, num=args.num,
                 starts_seed=VALIDATION_SEED if args.stage == "tune" else TEST_SEED, num_evals=args.evals,
                 env_settings=SETTINGS[names[0]][1], log=lambda m: print(m, flush=True),
                 command=["python", "experiments/ppo.py"] + (argv if argv is not None else sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
