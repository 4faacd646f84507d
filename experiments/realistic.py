"""The perceptual coupling under the realistic preset (a 60 Hz camera 20 ms late, 2 mm noise, 2 % lost frames, the
string's length, the ball's mass and the arm's damping drawn per rollout: mjx_ballcup.config.REALISTIC), both
baselines retuned for it and the learned coupling trained under it. Studies of the engine, each a folder
``--root/realistic_STUDY``; ``mjx-ballcup report DIR`` regenerates a study's report from its store:

  pd     the PD coupling's seven gains searched again under the preset by the shipped tuned PD's search
         (mjx_ballcup.tuning.SEARCH: CEM from five starts on training starts of seed 11 at 4x, each
         iteration's mean scored on 200 validation starts at 4x and 5x, a local grid and a plain two-gain grid; every
         rollout of it under the preset), the nominal tuned PD (mjx_ballcup.config.TUNED_PD) its incumbent: it stays
         unless a candidate beats it there by more than 2 paired std errors (mjx_ballcup.tuning.choose)
  ablation  the main job's phase (b) (mjx_ballcup.config.robust_phase_b) under the preset from the retuned PD, and one
         change at a time (ABLATION), learning seeds 310-312, on 200 VALIDATION starts per level at 3x, 4x, 5x
  final  the main job's recipe and the ablation's choice (CHOSEN) trained under the preset from the retuned PD,
         learning seeds 300-309 (shared with no other run), on 1000 test starts of a fresh seed (TEST_SEED here, used
         by no other study) per level at 0x-8x under the preset, with no coupling, the first-guess PD, the nominal
         tuned PD and the retuned PD ('hand', the gains phase (b) starts from) on the same starts (the nominal
         learned coupling under the preset: results/perception, experiments/perception.py)
  ship   the chosen recipe's median learning seed by success on 200 validation starts at 3x-5x under the preset
         shipped as the package's realistic_learned policy, the retuned PD on its start as realistic_tuned_pd
         (results: realistic_final/shipped.json)

The physics is the configured one (--backend, default auto: C MuJoCo on the CPU). A rerun measures only what is
missing; tiny sizes for a smoke test: ``python experiments/realistic.py --root runs/rl --quick``.
"""

from __future__ import annotations

import argparse
import os
import sys

from mjx_ballcup import conditions, config, seeds
from mjx_ballcup.physics import CHOICES, DEFAULT

START = "reproduce_a_hand"  # the shipped phase (a) policy every PD search and robust study starts from
TEST_SEED = 20_261_224  # this study's test starts: a seed no other study used
PRESET = conditions.PRESET  # the realistic preset's task settings
LEVELS = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0)
FINAL = PRESET | {"seed": 300, "seeds": 10, "evaluation.seed": TEST_SEED, "evaluation.num": 1000,
                  "evaluation.noise_scales": LEVELS,
                  "evaluation.couplings": ("none", "first_guess_pd", "tuned_pd", "hand", "learned")}
QUICK = {"seeds": 2, "phase_b.iterations": 3, "phase_b.samples": 2, "phase_b.conditions": 2, "evaluation.num": 4,
         "evaluation.noise_scales": (0.0, 4.0)}
VALIDATION = dict(seed=seeds.VALIDATION_SEED, num=200, levels=(3.0, 4.0, 5.0))
SIGMA, B = "phase_b.strategy.sigma", "phase_b"
# the main job's recipe under the preset and one change at a time, on validation starts (seeds 310-312)
ABLATION = {"base": {}, "iterations_40": {f"{B}.iterations": 40}, "sigma_half": {SIGMA: (0.0, 150.0, 7.5)},
            "starts_16": {f"{B}.conditions": 16, f"{B}.samples": 15},  # the same trials per iteration, 16 draws
            "starts_16_40": {f"{B}.conditions": 16, f"{B}.samples": 15, f"{B}.iterations": 40},
            # added later (a quarter of the std mended learning under a 40 ms delay: experiments/factors.py)
            "sigma_quarter": {SIGMA: (0.0, 75.0, 3.75)}, "sigma_quarter_40": {SIGMA: (0.0, 75.0, 3.75),
                                                                                f"{B}.iterations": 40}}
ABLATE = {"seed": 310, "seeds": 3, "evaluation.seed": VALIDATION["seed"], "evaluation.num": VALIDATION["num"],
          "evaluation.noise_scales": VALIDATION["levels"], "evaluation.couplings": ("hand", "learned")}
CHOSEN = "iterations_40"  # the ablation's best mean on validation starts at 3x-5x (results/realistic_ablation)
VALUES = {"realistic": {}, CHOSEN: ABLATION[CHOSEN]}  # the main job's recipe under the preset, and the chosen one
SHIPPED_VALUE = 1  # the chosen recipe's policies ship
STUDIES = ("pd", "ablation", "final", "ship")


def pd_search(root: str, backend: str, quick: bool, log, command) -> dict:
    """The retuned PD's record (runs the search where it is missing)."""
    from mjx_ballcup import tuning

    return tuning.retune_into(os.path.join(root, "realistic_pd"), START, PRESET, quick=quick, backend=backend,
                              log=log, command=command)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="results", help="the studies' folders: ROOT/realistic_STUDY")
    p.add_argument("--studies", nargs="+", choices=STUDIES, default=list(STUDIES))
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    log = lambda m: print(m, flush=True)  # noqa: E731
    command = ["python", "experiments/realistic.py"] + (argv if argv is not None else sys.argv[1:])
    from mjx_ballcup import ship, tuning

    rec = pd_search(args.root, args.backend, args.quick, log, command)  # (the final study starts from its gains)
    log(f"retuned PD: {rec['gains']}")
    gains = tuning.overrides(rec["gains"])
    final = os.path.join(args.root, "realistic_final")
    changes = FINAL | gains | {"task.backend": args.backend} | (QUICK if args.quick else {})
    cfg = config.override(config.default_config(), changes)
    if "ablation" in args.studies:  # (no figures: its report's tables are what it is read for)
        mb.sweep(config.override(cfg, ABLATE | (QUICK if args.quick else {})), out=os.path.join(
            args.root, "realistic_ablation"), name="realistic_ablation", start=START, log=log, command=command,
            values=dict(list(ABLATION.items())[:2]) if args.quick else ABLATION, figures=False)
    if "final" in args.studies:
        mb.sweep(cfg, values=VALUES, out=final, name="realistic_final", start=START, log=log,
                 command=command)
    if "ship" in args.studies:
        folder = os.path.join(args.root, "policies") if args.quick else ship.DATA
        val = VALIDATION | (dict(num=4) if args.quick else {})
        got = ship.ship_learned(final, SHIPPED_VALUE, "realistic_learned", validation=val, folder=folder, log=log,
                                what=("the learned coupling trained under the realistic preset (experiments/"
                                      "realistic.py final, its chosen recipe), the median of its learning seeds by "
                                      "mean success on validation starts at 3x-5x under the preset"))
        ship.ship_reference(final, SHIPPED_VALUE, "hand", "realistic_tuned_pd", start=START, folder=folder, what=(
            "the PD coupling retuned under the realistic preset (results/realistic_pd/pd_search.json) on the w and "
            "refitted ybar phase (b) of the realistic study starts from"))
        log(f"shipped realistic_learned (seed {got['seed']}) and realistic_tuned_pd into {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
