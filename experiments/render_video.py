"""Render a saved policy catching the ball under a perturbed start: an animated GIF and an image strip.

The same as ``mjx-ballcup video`` (``mjx_ballcup.render.video``), kept as a script for the studies that render from
a process of their own (experiments/reproduce.py): the rollout on --backend (default auto: C MuJoCo on the CPU), its
states replayed through C MuJoCo's offscreen renderer (EGL or OSMesa, whichever this machine has: probed in a
subprocess before mujoco is imported). Where neither works it says so and exits 0 with a ``NAME_skipped.txt``.

Writes into --out: <name>.gif, <name>_strip.png, <name>.json (start, outcome, physics).
  python experiments/render_video.py --policy robust_learned --out runs/video
"""

from __future__ import annotations

import sys

from mjx_ballcup import cli


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
    return cli.main(["video", *argv])


if __name__ == "__main__":
    sys.exit(main())
