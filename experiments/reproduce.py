"""Reproduce the paper's evaluation: both phases in both protocols over 10 seeds, robustness, Fig. 5, the video.

Two studies of the study engine (``mjx_ballcup.study.sweep``), each a folder with its store and report
(``mjx-ballcup report DIR`` regenerates it), on the fields' own defaults (``Config()``: the first-guess PD
coupling, kp 20, kd 4, phase (b) at the paper's training noise):

  a  phase (a) from the shipped demonstration, PoWER on w at the nominal start, in the paper's protocol (1 rollout
     per iteration, importance sampling over the best 10 of the history, 40 trials) and batched (16 rollouts per
     iteration, this iteration's only, 10 iterations): trials to the first and to consistent nominal success.
  b  phase (b) from the first seed's paper-protocol phase-(a) policy (ybar refitted, the coupling started at the
     first-guess PD), PoWER on (w, kappa, delta): the paper's protocol (4 rollouts per
     iteration from one perturbed start each, importance sampling over the history, 100 iterations, the mean
     policy monitored on 8 fresh starts), batched (7 samples x 8 starts, 40 iterations) and, beyond the paper,
     batched at 2x the training noise. Every seed's policy, no coupling and the PD coupling on 200 test starts at
     0, 0.5, ..., 3x the paper's training stds.

Then Fig. 5 (``fig5.png``: the cup's and the ball's paths under no, the PD and the learned coupling from one
perturbed start, the first test start where the uncoupled primitive misses and the learned coupling catches) and
the video of that catch (``catch.gif``; skipped cleanly without OpenGL), both of the batched protocol's first
seed (a fixed rule, not a chosen seed). A rerun measures only what is missing; tiny sizes for a smoke test:
``python experiments/reproduce.py --out runs/r --quick``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

from mjx_ballcup.physics import CHOICES, DEFAULT

SEEDS = 10
BATCHED_B = {"phase_b.samples": 7, "phase_b.conditions": 8}  # the batched preset's phase (b)
STUDIES = {
    "a": dict(phases="a", changes={},
              values={"paper": {},  # the paper preset's phase (a): 40 iterations of 1 rollout, over the history
                      "batched": {"phase_a.iterations": 10, "phase_a.samples": 16,
                                  "phase_a.strategy.reuse_history": False}}),
    # the reference rows: no coupling and the PD phase (b) starts from (Config()'s first-guess gains, "hand")
    "b": dict(phases="both", changes={"evaluation.noise_scales": (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0),
                                      "evaluation.couplings": ("none", "hand", "learned")},
              values={"paper": {"phase_b.iterations": 100, "phase_b.samples": 4, "phase_b.conditions": 1,
                                "phase_b.eval_conditions": 8, "phase_b.strategy.reuse_history": True},
                      "batched": BATCHED_B,
                      "batched_2x": BATCHED_B | {"phase_b.noise_scale": 2.0}}),
}
QUICK = {"seeds": 2, "phase_a.iterations": 2, "phase_b.iterations": 2, "phase_b.eval_conditions": 0,
         "evaluation.num": 4, "evaluation.noise_scales": (0.0, 2.0)}
QUICK_VALUE = {"phase_a.iterations": 2, "phase_a.samples": 2, "phase_b.iterations": 2, "phase_b.samples": 2,
               "phase_b.conditions": 2, "phase_b.eval_conditions": 0}
FIGURE_VALUE = "batched"  # Fig. 5 and the video: this value's first learning seed


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/reproduce")
    p.add_argument("--studies", nargs="+", choices=list(STUDIES), default=list(STUDIES))
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--no-video", action="store_true", help="Fig. 5 without the video")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    from mjx_ballcup import config as config_lib

    command = ["python", "experiments/reproduce.py"] + (argv if argv is not None else sys.argv[1:])
    for name in args.studies:
        s = STUDIES[name]
        changes = s["changes"] | {"seeds": SEEDS, "task.backend": args.backend} | (QUICK if args.quick else {})
        values = {k: v | ({f: x for f, x in QUICK_VALUE.items() if f in v} if args.quick else {})
                  for k, v in s["values"].items()}
        mb.sweep(config_lib.override(config_lib.Config(), changes), values=values, out=os.path.join(args.out, name),
                 name=f"reproduce_{name}", phases=s["phases"], log=lambda m: print(m, flush=True), command=command)
    if "b" in args.studies:
        figure(args, os.path.join(args.out, "b"))
    return 0


def figure(args, out):
    """Fig. 5 and the video, of FIGURE_VALUE's first seed on the study's test starts at 1x."""
    from mjx_ballcup import build, figures, policyfile, runfolder, study
    from mjx_ballcup import config as config_lib

    t = runfolder.read_json(os.path.join(out, "table.json"))
    value = next(v["index"] for v in t["values"] if v["label"] == FIGURE_VALUE)
    seed = t["seeds"][0]
    cfg = config_lib.override(config_lib.Config(), {"task.backend": args.backend})
    coupled, learned, _ = policyfile.load_policy(study.policy(out, value, seed))
    _, params_a, _ = policyfile.load_policy(study.policy(out, value, seed, phase="a"))
    policies = build.evaluation_variants(cfg, coupled, params_a.weights, learned, ["none", "hand", "learned"])
    fig = figures.trajectories(os.path.join(out, "fig5.png"), build.load_env(cfg), coupled, policies,
                               seed=t["test_seed"], backend=cfg.task.backend)
    info = dict(value=FIGURE_VALUE, seed=seed, test_seed=t["test_seed"], noise_scale=1.0, **fig)
    earlier = runfolder.read_json(os.path.join(out, "fig5.json"), {}) or {}
    if earlier.get("video") and earlier.get("start_index") == fig["start_index"]:
        info["video"] = earlier["video"]  # a rerun without the video keeps the record of the one made
    print(f"Fig. 5: start {fig['start_index']} ({fig['rule']}): {fig['success']}", flush=True)
    if not args.no_video:
        subprocess.run([sys.executable, os.path.join(os.path.dirname(os.path.abspath(__file__)), "render_video.py"),
                        "--policy", study.policy(out, value, seed), "--out", out, "--seed", str(t["test_seed"]),
                        "--start-index", str(fig["start_index"]), "--noise-scale", "1", "--backend",
                        cfg.task.backend], check=True)
        video = os.path.join(out, "catch.json")  # render_video's record, kept in fig5.json
        if os.path.exists(video):
            info["video"] = runfolder.read_json(video)
            os.remove(video)
    runfolder.write_json(os.path.join(out, "fig5.json"), info)


if __name__ == "__main__":
    sys.exit(main())
