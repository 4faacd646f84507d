"""The paper's protocol on this task, 10 seeds: phase (a) from two demonstrations, phase (b) until the tuned PD.

Two studies of the study engine (``mjx_ballcup.study.sweep``), each a folder with its store and report
(``mjx-ballcup report DIR`` regenerates it):

  a  phase (a) in the paper's protocol (1 rollout per iteration, importance sampling over the best 10 of the
     history, sigma_w 5; the main job's phase (a)), 150 trials per seed, from the shipped near miss and from a
     clear miss (mjx_ballcup/data/demonstration_far.npz, ``experiments/make_demonstration.py --miss-range 0.18
     0.25``): trials to the first nominal success and to consistent success. The paper: 60-80 trials.
  b  phase (b) in the paper's protocol (4 rollouts per iteration on one start drawn at 1x, importance sampling over
     the best 10 of the history) for 2,000 trials per seed, from the shipped phase (a) policy ``reproduce_a_hand``:
     the paper preset (from the first-guess PD, w learned too), sigma_300 (the coupling only, the robust recipe's
     std) and zero_300 (the same from zero coupling); each seed's mean policy evaluated at 100, 200, 400, 800
     and 2,000 trials on 200 test starts at 1x, 2x and 3x; the tuned PD on the same starts is the reference (a seed
     matches it at or above the lower end of its 95 % Wilson interval). The paper: converges after 600-800 trials.

The physics is the configured one (--backend, default auto: C MuJoCo on the CPU). A rerun measures only what is
missing; tiny sizes for a smoke test: ``python experiments/paper_protocol.py --out runs/pp --quick``.
"""

from __future__ import annotations

import argparse
import os
import sys

from mjx_ballcup.physics import CHOICES, DEFAULT

SEEDS = 10
# the paper preset's phase (b) without its monitoring rollouts (evaluated on test starts at the points instead)
PHASE_B = {"phase_b.iterations": 500, "phase_b.eval_conditions": 0}
STUDIES = {
    "a": dict(preset="paper", phases="a", changes={"phase_a.iterations": 150},
              values={"near (shipped)": {"task.demonstration": "demonstration"},
                      "far": {"task.demonstration": "demonstration_far"}}),
    "b": dict(preset="paper", start="reproduce_a_hand", points=(25, 50, 100, 200),
              changes=PHASE_B | {"evaluation.noise_scales": (1.0, 2.0, 3.0),
                                 "evaluation.couplings": ("tuned_pd", "learned")},
              values={"paper": {},  # from the first-guess PD (kp 20, kd 4), w learned too, sigma (2, 20, 4)
                      "sigma_300": {"phase_b.strategy.sigma": (0.0, 300.0, 15.0)},  # the coupling only
                      "zero_300": {"phase_b.strategy.sigma": (0.0, 300.0, 15.0), "primitive.coupling_init": "zero"}}),
}
QUICK = {"seeds": 2, "phase_a.iterations": 3, "phase_b.iterations": 3, "evaluation.num": 4,
         "evaluation.noise_scales": (1.0, 2.0)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/paper_protocol")
    p.add_argument("--studies", nargs="+", choices=list(STUDIES), default=list(STUDIES))
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    from mjx_ballcup import config as config_lib

    for name in args.studies:
        s = STUDIES[name]
        changes = s["changes"] | {"seeds": SEEDS, "task.backend": args.backend} | (QUICK if args.quick else {})
        cfg = config_lib.override(config_lib.preset(s["preset"]), changes)
        mb.sweep(cfg, values=s["values"], out=os.path.join(args.out, name), name=f"paper_protocol_{name}",
                 start=s.get("start"), phases=s.get("phases", "both"),
                 points=(1, 2) if args.quick and s.get("points") else s.get("points", ()),
                 log=lambda m: print(m, flush=True),
                 command=["python", "experiments/paper_protocol.py"] + (argv if argv is not None else sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
