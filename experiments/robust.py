"""Robustness of the learned perceptual coupling against a tuned PD coupling (paper §IV-B, Fig. 6).

The paper's claim is that learning makes the coupling robust: the learned coupling succeeds wherever the hand-tuned
one does, and beyond. Studies of the engine (``mjx_ballcup.study.sweep``; ``mjx_ballcup.tuning.search_into``), each a
folder ``--root/robust_STUDY``; ``mjx-ballcup report DIR`` regenerates a study's report from its store:

  pd        the PD coupling's seven gains (kp, kd per axis, onset) searched by CEM on training starts of seed 11 at 4x
            the paper's stds, from the shipped phase-(a) policy reproduce_a_hand: 5 runs of 16 iterations from 5
            starts, each iteration's mean scored on 200 validation starts at 4x and 5x (convergence), a local grid
            around the best and a plain two-gain grid; the earlier gains (EARLIER_PD, a one-run search on MJX physics)
            stay unless a candidate beats them there by more than 2 paired std errors (mjx_ballcup.tuning.choose;
            a candidate did: mjx_ballcup.config.TUNED_PD holds it); runs 3 and 4 were added to the 3-run search
            (the learner's tuning budget), its choice their incumbent by the same rule: pd_search.json, report.md
  ablation  PoWER phase (b) from reproduce_a_hand with the tuned PD coupling, one change at a time from the
            development recipe DEV, 2 learning seeds each, on 200 VALIDATION starts per level at 3x, 4x, 5x
  final     the final recipe (the main job's phase (b), mjx_ballcup.config.robust_phase_b: the ablation's
            first_final_starts_4), learning seeds 100-109 (no ablation run shares one), on 1000 TEST starts per level
            at 0x-8x, with no coupling, the first-guess PD and the tuned PD on the same starts
  long      the final recipe continued to 84 iterations (20,160 trials), 3 seeds (200-202), the policy at 5, 10, 20 and
            40 iterations and at the end evaluated on the validation starts (a held-out learning curve)
  ship      the final study's median learning seed by success on 200 validation starts at 3x-5x shipped as the
            package's robust_learned policy, the tuned PD on its start as robust_tuned_pd, with their test rows
            (mjx_ballcup.ship; results: robust_final/shipped.json)

The physics is the configured one (--backend, default auto: C MuJoCo on the CPU). A rerun measures only what is
missing; tiny sizes for a smoke test: ``python experiments/robust.py --root runs/rb --quick``.
"""

from __future__ import annotations

import argparse
import os
import sys

from mjx_ballcup import seeds
from mjx_ballcup.physics import CHOICES, DEFAULT

START = "reproduce_a_hand"  # a shipped policy (mjx_ballcup/data/policies/): phase (a)'s w, ybar refitted
VALIDATION = {"evaluation.seed": seeds.VALIDATION_SEED, "evaluation.num": 200,
              "evaluation.noise_scales": (3.0, 4.0, 5.0)}
# the PD search (mjx_ballcup.tuning.SEARCH): five CEM runs from five starts, each iteration's mean scored on
# validation starts, then a local grid; the incumbent it was compared with: the gains of the project's earlier
# one-run CEM search (on MJX physics), which this search replaced (mjx_ballcup.config.TUNED_PD holds its choice;
# tests/test_config.py ties the two)
EARLIER_PD = dict(kp=[194.1826171875, 352.82373046875, 32.778968811035156], kd=[2.79069185256958, 0.0, 0.0],
                  t_on=0.12208212912082672)
# the test table's levels: 0, 0.5, ..., 5 x the paper's stds, then 6x and 8x (twice the 4x training noise: the
# paper's "double the standard deviations seen in the reinforcement learning process")
TEST = {"evaluation.seed": seeds.TEST_SEED, "evaluation.num": 1000,
        "evaluation.noise_scales": tuple(0.5 * k for k in range(11)) + (6.0, 8.0),
        "evaluation.couplings": ("none", "first_guess_pd", "tuned_pd", "learned")}
SIGMA, B = "phase_b.strategy.sigma", "phase_b"
# the development recipe: phase (b) from the tuned PD, coupling only (w frozen), at 4x, the coupling's exploration
# std about 10 % of the tuned gains (kappa = kp / (tau^2 (g - x0 + a)) ~ 1000-1400)
DEV = {SIGMA: (0.0, 100.0, 5.0), f"{B}.noise_scale": 4.0, f"{B}.samples": 15, f"{B}.conditions": 16,
       f"{B}.iterations": 15, f"{B}.common_starts": True, f"{B}.strategy.buffer_size": 10,
       f"{B}.strategy.reuse_history": False, f"{B}.strategy.time_varying": False,
       f"{B}.strategy.adapt_variance": False, f"{B}.strategy.sigma_decay": 1.0}
FIRST_FINAL = {SIGMA: (0.0, 300.0, 15.0), f"{B}.iterations": 20}
# one change at a time from DEV (the second block from the first final recipe): name -> overrides
ABLATION = {
    "base": {},
    "sigma_large": {SIGMA: (0.0, 300.0, 15.0)},
    "sigma_xlarge": {SIGMA: (0.0, 600.0, 30.0)},
    "greedy": {f"{B}.strategy.buffer_size": 3},  # the update over this iteration's best 3 samples, not 10
    "with_w": {SIGMA: (2.0, 100.0, 5.0)},  # w learned too
    "noise_5x": {f"{B}.noise_scale": 5.0},
    "start_zero": {"primitive.coupling_init": "zero"},
    "start_default": {"primitive.hand_kp": 20.0, "primitive.hand_kd": 4.0, "primitive.hand_t_on": 0.0},
    "noise_2x": {f"{B}.noise_scale": 2.0},
    "sigma_small": {SIGMA: (0.0, 20.0, 1.0)},
    "independent_starts": {f"{B}.common_starts": False},
    "starts_4": {f"{B}.conditions": 4, f"{B}.samples": 60},  # the same trials
    "history": {f"{B}.strategy.reuse_history": True},  # importance sampling over the best 10 of the history
    "time_varying": {f"{B}.strategy.time_varying": True},
    "adapt_variance": {f"{B}.strategy.adapt_variance": True},
    "noise_1x": {f"{B}.noise_scale": 1.0},
    "first_final": FIRST_FINAL,
    "first_final_decay": FIRST_FINAL | {f"{B}.strategy.sigma_decay": 0.9},
    "first_final_starts_4": FIRST_FINAL | {f"{B}.conditions": 4, f"{B}.samples": 60},
    "first_final_decay_starts_4": FIRST_FINAL | {f"{B}.strategy.sigma_decay": 0.9, f"{B}.conditions": 4,
                                                 f"{B}.samples": 60},
}
STUDIES = {
    "ablation": dict(changes=DEV | VALIDATION | {"evaluation.couplings": ("tuned_pd", "learned"), "seeds": 2},
                     values=ABLATION),
    "final": dict(changes=TEST | {"seed": 100, "seeds": 10}, values={"final": {}}),
    "long": dict(changes=VALIDATION | {"seed": 200, "seeds": 3, f"{B}.iterations": 84,
                                       "evaluation.couplings": ("tuned_pd", "learned")},
                 values={"final": {}}, points=(5, 10, 20, 40)),
}
QUICK = {"seeds": 2, f"{B}.iterations": 3, f"{B}.samples": 2, f"{B}.conditions": 2, "evaluation.num": 4,
         "evaluation.noise_scales": (0.0, 3.0)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="results", help="the studies' folders: ROOT/robust_STUDY")
    p.add_argument("--studies", nargs="+", choices=["pd", *STUDIES, "ship"], default=["pd", *STUDIES, "ship"])
    p.add_argument("--ablation", nargs="+", choices=list(ABLATION), default=None, help="a subset of the variants "
                   "(the first is the reference)")
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import tuning

    log = lambda m: print(m, flush=True)  # noqa: E731
    command = ["python", "experiments/robust.py"] + (argv if argv is not None else sys.argv[1:])
    if "pd" in args.studies:
        size = tuning.SEARCH_QUICK if args.quick else {}  # the search: mjx_ballcup.tuning.SEARCH
        rec = tuning.search_into(os.path.join(args.root, "robust_pd"), START, **(tuning.SEARCH | size),
                                 incumbent=EARLIER_PD, backend=args.backend, log=log, command=command)
        log(f"tuned PD: {rec['gains']}")
    for name in [s for s in args.studies if s in STUDIES]:
        s = STUDIES[name]
        values = s["values"] if name != "ablation" or not args.ablation else {v: ABLATION[v] for v in args.ablation}
        if args.quick and name == "ablation" and not args.ablation:
            values = {v: ABLATION[v] for v in ("base", "start_zero")}
        changes = s["changes"] | {"task.backend": args.backend} | (QUICK if args.quick else {})
        if args.quick and name == "long":
            changes |= {f"{B}.iterations": 4}
        mb.sweep(config_lib.override(config_lib.default_config(), changes), values=values,
                 out=os.path.join(args.root, f"robust_{name}"), name=f"robust_{name}", start=START,
                 points=(1, 2) if args.quick and s.get("points") else s.get("points", ()), log=log, command=command)
    if "ship" in args.studies:  # the final study's median seed on validation starts, and the tuned PD it started from
        from mjx_ballcup import ship

        final, folder = os.path.join(args.root, "robust_final"), os.path.join(args.root, "policies") if args.quick \
            else ship.DATA
        val = dict(seed=seeds.VALIDATION_SEED, num=4 if args.quick else 200, levels=(3.0, 4.0, 5.0))
        rec = ship.ship_learned(final, 0, "robust_learned", validation=val, folder=folder, log=log, what=(
            "the learned coupling of the robustness study's final recipe (experiments/robust.py final), the median "
            "of its learning seeds by mean success on validation starts at 3x-5x"))
        ship.ship_reference(final, 0, "tuned_pd", "robust_tuned_pd", start=START, folder=folder, what=(
            "the tuned PD coupling (mjx_ballcup.config.TUNED_PD) on the w and refitted ybar phase (b) of the "
            "robustness study starts from"))
        log(f"shipped robust_learned (seed {rec['seed']}) and robust_tuned_pd into {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
