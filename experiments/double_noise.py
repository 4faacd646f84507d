"""Twice the training noise: the learned coupling trained at 4x the paper's start stds, tested at 8x (the paper's
"consistently well at double the standard deviations seen in the reinforcement learning process"), and what moves
it. Studies of the engine, each a folder ``--root/double_noise_STUDY``; ``mjx-ballcup report DIR`` regenerates a
study's report from its store:

  ablation  the main job's phase (b) (mjx_ballcup.config.robust_phase_b, trained at 4x) from the tuned PD on the
            shipped phase-(a) policy, and one change at a time (ABLATION: the training noise, a longer budget, more
            starts per iteration, a wider velocity-gain std, a mixture of training noises, more coupling kernels
            M: 22, 45 and the forcing term's 91 instead of 11), learning seeds 320-322, on 200 VALIDATION starts
            per level at 4x, 6x and 8x
  final     the main job's recipe and the ablation's choice (CHOSEN; then LATER, the best of the values added
            later), learning seeds 330-339 (shared with no other run), on 1000 test starts of a fresh seed
            (TEST_SEED here, used by no other study) per level at 1x-8x,
            with no coupling, the first-guess PD and the tuned PD on the same starts
  restarts  22 coupling kernels, each seed's policy the best of 4 runs on 1000 VALIDATION starts at the training
            noise (4x; mjx_ballcup.restarts), learning seeds 340-349 (their runs 340-379, shared with no other run),
            on 1000 test starts of another fresh seed (RESTARTS_TEST_SEED) per level at 1x-8x, as final; then
            (appended) 22 kernels without restarts, seeds 340-349 (restart 0's keys in a program of 10 runs:
            other runs, by float32 rounding), on the same starts

The physics is the configured one (--backend, default auto: C MuJoCo on the CPU). A rerun measures only what is
missing; tiny sizes for a smoke test: ``python experiments/double_noise.py --root runs/dn --quick``.
"""

from __future__ import annotations

import argparse
import os
import sys

from mjx_ballcup import seeds
from mjx_ballcup.physics import CHOICES, DEFAULT

START = "reproduce_a_hand"  # the shipped phase (a) policy every PD search and robust study starts from
TEST_SEED = 20_261_225  # this study's test starts: a seed no other study used
SIGMA, B = "phase_b.strategy.sigma", "phase_b"
# the main job's recipe and one change at a time (its sigma: (0, 300, 15), w frozen; 20 iterations of 60 x 4)
ABLATION = {"base": {}, "noise_6x": {f"{B}.noise_scale": 6.0}, "noise_8x": {f"{B}.noise_scale": 8.0},
            "iterations_40": {f"{B}.iterations": 40}, "starts_16": {f"{B}.conditions": 16, f"{B}.samples": 15},
            "delta_x2": {SIGMA: (0.0, 300.0, 30.0)}, "noise_6x_40": {f"{B}.noise_scale": 6.0, f"{B}.iterations": 40},
            # a mixture: each training start's scale drawn uniformly between the two (added after the first seven)
            **{f"mix_{lo:g}_8x": {f"{B}.noise_scale": (lo, 8.0)} for lo in (0.0, 2.0, 4.0)},
            # more coupling kernels (added after the mixtures): the start's coupling carries over to them
            **{f"kernels_{m}": {"primitive.num_coupling_kernels": m} for m in (22, 45, 91)},
            # then (their best, 22, with 40 iterations, and a count between 11 and 22)
            "kernels_22_40": {"primitive.num_coupling_kernels": 22, f"{B}.iterations": 40},
            "kernels_16": {"primitive.num_coupling_kernels": 16}}
ABLATE = {"seed": 320, "seeds": 3, "evaluation.seed": seeds.VALIDATION_SEED, "evaluation.num": 200,
          "evaluation.noise_scales": (4.0, 6.0, 8.0), "evaluation.couplings": ("tuned_pd", "learned")}
CHOSEN = "iterations_40"  # the ablation's best median at 8x on validation starts (results/double_noise_ablation)
LATER = ("kernels_22",)  # the best median at 8x of the values added later (the kernels), tested as a third value
FINAL = {"seed": 330, "seeds": 10, "evaluation.seed": TEST_SEED, "evaluation.num": 1000,
         "evaluation.noise_scales": (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0),
         "evaluation.couplings": ("none", "first_guess_pd", "tuned_pd", "learned")}
QUICK = {"seeds": 2, f"{B}.iterations": 3, f"{B}.samples": 2, f"{B}.conditions": 2, "evaluation.num": 4,
         "evaluation.noise_scales": (8.0,)}
RESTARTS_TEST_SEED = 20_261_227  # the restarts study's test starts: a seed no other study used
RESTARTS = FINAL | {"seed": 340, "evaluation.seed": RESTARTS_TEST_SEED}
# then (after its test) the recipe without restarts on the same test starts (seeds 340-349, restart 0's keys)
BEST_OF = {"kernels_22_best_of_4": ABLATION["kernels_22"] | {f"{B}.restarts": 4}, "kernels_22": ABLATION["kernels_22"]}
STUDIES = ("ablation", "final", "restarts")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="results", help="the studies' folders: ROOT/double_noise_STUDY")
    p.add_argument("--studies", nargs="+", choices=STUDIES, default=list(STUDIES))
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    from mjx_ballcup import config

    log = lambda m: print(m, flush=True)  # noqa: E731
    command = ["python", "experiments/double_noise.py"] + (argv if argv is not None else sys.argv[1:])
    quick = QUICK if args.quick else {}
    base = config.override(config.default_config(), {"task.backend": args.backend})
    if "ablation" in args.studies:  # (no figures: its report's tables are what it is read for)
        mb.sweep(config.override(base, ABLATE | quick), out=os.path.join(args.root, "double_noise_ablation"),
                 name="double_noise_ablation", start=START, log=log, command=command, figures=False,
                 values=dict(list(ABLATION.items())[:2]) if args.quick else ABLATION)
    if "final" in args.studies:
        if CHOSEN is None:
            p.error("the final study needs CHOSEN: the ablation's choice, read from its report")
        values = {"main_job": {}, CHOSEN: ABLATION[CHOSEN], **{k: ABLATION[k] for k in LATER}}
        mb.sweep(config.override(base, FINAL | quick), values=values,
                 out=os.path.join(args.root, "double_noise_final"), name="double_noise_final", start=START, log=log,
                 command=command)
    if "restarts" in args.studies:
        quick_restarts = quick | ({f"{B}.restart_starts": 4} if args.quick else {})
        mb.sweep(config.override(base, RESTARTS | quick_restarts), values=BEST_OF,
                 out=os.path.join(args.root, "double_noise_restarts"), name="double_noise_restarts", start=START,
                 log=log, command=command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
