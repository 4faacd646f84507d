"""The shipped couplings under realistic perception and an uncertain model: each perception and model factor alone
at several strengths, and together, on test starts at 1x-8x the paper's start noise; no learning, no retuning.

One study of ``mjx_ballcup.conditions`` (``mjx-ballcup report DIR`` regenerates it): the shipped robust policy
``robust_learned`` and, on its forcing weights, no coupling, the first-guess PD (kp 20, kd 4) and the tuned PD
(``mjx_ballcup.config.TUNED_PD``), each under

  simulator       the simulator's exact ball state every control step (what every policy was trained and tuned on)
  latency         a camera at the control rate (100 Hz), no noise, frames used 0-60 ms after they were taken
  noise           1-20 mm (std per axis) on every frame's ball position
  camera          60 and 30 Hz frames, sample and hold (100 Hz: the control rate)
  drop            2-30 % of the frames lost
  realistic       20 ms, 2 mm, 60 Hz and 2 % together
  string          the string's length drawn per rollout, std 2-10 mm (mjx_ballcup.uncertainty)
  ball mass       the ball's mass, std 5-20 %
  damping         each arm joint's damping, std 10-30 %
  torque noise    each joint's torque plus noise at every control step, std 1-5 % of its limit
  friction        each arm joint's dry friction, |normal| of std 1-5 % of its torque limit
  cup radius      the cup's inner radius, std 1-2 mm
  model           string 5 mm, ball 5 %, damping 20 % together
  realistic preset  the realistic preset's task: the realistic perception and the model together

the velocity the coupling uses from the tracker (finite differences of the received frames) wherever a camera is in
the loop. The physics is the configured one (--backend, default auto: C MuJoCo on the CPU). A rerun measures only
what is missing; tiny sizes for a smoke test: ``python experiments/perception.py --out runs/perception --quick``.
"""

from __future__ import annotations

import argparse
import sys

from mjx_ballcup import conditions
from mjx_ballcup.physics import CHOICES, DEFAULT

CONDITIONS = conditions.NAMED  # every factor alone at several strengths, and together (mjx_ballcup.conditions)
COUPLINGS = ("none", "first_guess_pd", "tuned_pd", "learned")
LEVELS = (1.0, 2.0, 4.0, 5.0, 8.0)
NUM = 500


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/perception")
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    quick = args.quick
    conditions.run(args.out, policy="robust_learned",
                   conditions=dict(list(CONDITIONS.items())[:3]) if quick else CONDITIONS,
                   couplings=COUPLINGS[-2:] if quick else COUPLINGS, levels=(4.0,) if quick else LEVELS,
                   num=4 if quick else NUM, backend=args.backend, name="perception",
                   log=lambda m: print(m, flush=True),
                   command=["python", "experiments/perception.py"] + (argv if argv is not None else sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
