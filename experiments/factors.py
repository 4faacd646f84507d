"""The couplings retuned and trained for one perception or model factor at a time, as experiments/realistic.py does
for the whole realistic preset. For the conditions named (mjx_ballcup.conditions.NAMED, the conditions of
experiments/perception.py), two studies of the engine:

  pd     ``--root/factors_pd/SLUG``: per condition, the PD coupling's seven gains searched again under it by the
         shipped tuned PD's search (mjx_ballcup.tuning.SEARCH: CEM from five starts on training starts of seed 11
         at 4x, each iteration's mean scored on 200 validation starts at 4x and 5x, a local grid and a plain
         two-gain grid; every rollout of it under the condition), the nominal tuned PD (config.TUNED_PD) its
         incumbent
  final  ``--root/factors_final``, one sweep whose values are the conditions: the main job's phase (b)
         (mjx_ballcup.config.robust_phase_b) under each condition from its retuned PD, learning seeds 400-409
         (shared with no run that chose the recipe), on 1000 test starts of a fresh seed (TEST_SEED here, used by
         no other study) per level at 0x-8x under the condition, with no coupling, the first-guess PD, the nominal
         tuned PD and the retuned PD ('hand', the gains phase (b) starts from) on the same starts (the nominal
         learned coupling under each condition: results/perception); a rerun with a condition more measures only it
  ablation  ``--root/factors_ablation``: under DELAYED (latency 40 ms, where phase (b) ended below its retuned PD)
         from its retuned PD, the main job's phase (b) and one change at a time (ABLATION: a smaller exploration
         std, a longer budget), learning seeds 410-412, on 200 VALIDATION starts per level at 3x, 4x, 5x; the
         choice (CHOSEN) joins the final study as one value more, 'DELAYED, CHOSEN', learning seeds 400-409

Default conditions: the strongest of each factor that cost the shipped couplings in results/perception (latency
20 ms, a 30 Hz camera, the string's length at std 5 mm) and a latency of 40 ms; about 40-50 min each on this 2-core
machine (the PD search 23-29 min). The physics is the configured one (--backend, default auto: C MuJoCo on the
CPU). A rerun measures only what is missing; tiny sizes for a smoke test:
``python experiments/factors.py --root runs/factors --quick --conditions "latency 20 ms"``.
"""

from __future__ import annotations

import argparse
import os
import sys

from mjx_ballcup import conditions, config, seeds
from mjx_ballcup.physics import CHOICES, DEFAULT

START = "reproduce_a_hand"  # the shipped phase (a) policy every PD search and robust study starts from
TEST_SEED = 20_261_226  # these studies' test starts: a seed no other study used
DEFAULT_CONDITIONS = ("latency 20 ms", "camera 30 Hz", "string 5 mm", "latency 40 ms")
LEVELS = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0)
FINAL = {"seed": 400, "seeds": 10, "evaluation.seed": TEST_SEED, "evaluation.num": 1000,
         "evaluation.noise_scales": LEVELS,
         "evaluation.couplings": ("none", "first_guess_pd", "tuned_pd", "hand", "learned")}
QUICK = {"seeds": 2, "phase_b.iterations": 3, "phase_b.samples": 2, "phase_b.conditions": 2, "evaluation.num": 4,
         "evaluation.noise_scales": (0.0, 4.0)}
DELAYED = "latency 40 ms"  # the condition under which phase (b) of the main job's recipe ended below the PD
SIGMA, B = "phase_b.strategy.sigma", "phase_b"
ABLATION = {"base": {}, "sigma_half": {SIGMA: (0.0, 150.0, 7.5)}, "sigma_quarter": {SIGMA: (0.0, 75.0, 3.75)},
            "iterations_40": {f"{B}.iterations": 40},
            # added after the first four (a smaller std did better at each halving)
            "sigma_eighth": {SIGMA: (0.0, 37.5, 1.875)}, "sigma_quarter_40": {SIGMA: (0.0, 75.0, 3.75),
                                                                              f"{B}.iterations": 40}}
ABLATE = {"seed": 410, "seeds": 3, "evaluation.seed": seeds.VALIDATION_SEED, "evaluation.num": 200,
          "evaluation.noise_scales": (3.0, 4.0, 5.0), "evaluation.couplings": ("hand", "learned")}
CHOSEN = "sigma_quarter"  # the ablation's best mean on validation starts at 3x-5x (results/factors_ablation)
STUDIES = ("pd", "ablation", "final")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="results", help="the studies' folders: ROOT/factors_pd, ROOT/factors_final")
    p.add_argument("--conditions", nargs="+", choices=[c for c in conditions.NAMED if c != "simulator"],
                   default=list(DEFAULT_CONDITIONS), metavar="NAME", help="conditions of mjx_ballcup.conditions.NAMED")
    p.add_argument("--studies", nargs="+", choices=STUDIES, default=list(STUDIES))
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    from mjx_ballcup import tuning

    log = lambda m: print(m, flush=True)  # noqa: E731
    command = ["python", "experiments/factors.py"] + (argv if argv is not None else sys.argv[1:])
    values = {}
    for name in args.conditions:
        task = conditions.NAMED[name]
        log(f"condition {name!r}: {task}")
        rec = tuning.retune_into(os.path.join(args.root, "factors_pd", conditions.slug(name)), START, task,
                                 quick=args.quick, backend=args.backend, log=log, command=command)
        log(f"retuned PD under {name!r}: {rec['gains']}")
        values[name] = task | tuning.overrides(rec["gains"])
    base, quick = config.override(config.default_config(), {"task.backend": args.backend}), QUICK if args.quick else {}
    if "ablation" in args.studies and DELAYED in values:  # (no figures: its tables are what it is read for)
        ablation = dict(list(ABLATION.items())[:2]) if args.quick else ABLATION
        mb.sweep(config.override(base, values[DELAYED] | ABLATE | quick), values=ablation,
                 out=os.path.join(args.root, "factors_ablation"), name="factors_ablation", start=START, log=log,
                 command=command, figures=False)
    if CHOSEN is not None and DELAYED in values:
        values[f"{DELAYED}, {CHOSEN}"] = values[DELAYED] | ABLATION[CHOSEN]
    if "final" in args.studies:
        mb.sweep(config.override(base, FINAL | quick), values=values, out=os.path.join(args.root, "factors_final"),
                 name="factors_final", start=START, log=log, command=command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
