"""PoWER against seven other policy-search methods on the same compiled Ball-in-a-Cup task, equal budgets, each
method's hyper-parameter searched the same way: tuned on validation starts, then tested with fresh seeds.

Studies of the engine's tune-then-test shape (``mjx_ballcup.selection.tune_and_test``) over the methods' presets
(``mjx_ballcup.method_params``: per protocol each method's fixed settings, its searched setting and grid); each a
folder ``--root/strategies_STUDY`` with the tune study (2 learning seeds, 100 validation starts at 4x and 5x),
choice.json, the test study (10 other seeds, 1000 test starts of seed 20261217 per level at 1x-5x) and report.md;
``mjx-ballcup report DIR`` regenerates them from the stores:

  batched               phase (b), 10 iterations x 24 samples x 4 starts (960 trials)
  few                   phase (b), 120 iterations x 8 samples x 1 start (the same 960 trials)
  few_power_no_history  as few, PoWER over each iteration's best 3 without importance sampling
  full                  phase (b) at the main job's sizes (4,800 trials)
  a                     phase (a) from the clear miss, 8 rollouts x 30 iterations: trials to consistent success
  std                   (tuning only) the std of the methods that search another setting, x0.25 to x4 (and x1)
  few_rwr_std           (tuning only) RWR's std in the few-rollouts protocol, x1 to x1/128, and the EM std refit

The physics is the configured one (--backend, default auto: C MuJoCo on the CPU). A rerun measures only what is
missing; tiny sizes for a smoke test: ``python experiments/compare_strategies.py batched --root runs/cs --quick
--methods power cem``.
"""

from __future__ import annotations

import argparse
import os
import sys

from mjx_ballcup import seeds
from mjx_ballcup.physics import CHOICES, DEFAULT

METHODS = ("power", "cem", "cmaes", "snes", "pibb", "reinforce", "enac", "rwr")  # method_params.METHODS (no jax here)
TEST_SEED = 20_261_217  # fresh for these studies: the robustness study's test seeds were 20261214 and 20261216
VALIDATION = dict(seed=seeds.VALIDATION_SEED, num=100, levels=(4.0, 5.0))
TEST = {"evaluation.seed": TEST_SEED, "evaluation.couplings": ("tuned_pd", "learned")}
TESTED = {"evaluation.num": 1000, "evaluation.noise_scales": (1.0, 2.0, 3.0, 4.0, 5.0)}
SIGMA_B = "phase_b.strategy.sigma"
STUDIES = {
    "batched": dict(protocol="batched", changes=TESTED),
    "few": dict(protocol="few", changes=TESTED, extend_edges=4),  # the earlier run extended 4 times (sigma to x0.0625)
    "few_power_no_history": dict(protocol="few", methods=("power",), changes=TESTED, extend_edges=4, fix={"power": {
        "phase_b.strategy.reuse_history": False, "phase_b.strategy.buffer_size": 3}}),
    "full": dict(protocol="batched", full=True, changes=TESTED),
    "a": dict(protocol="a", phases="a", changes={}),
    "std": dict(protocol="batched", test=False, extend_edges=4, variants={  # x1 too: its own reference
        f"{m} x{s:g}": (m, {SIGMA_B: s}) for m, ss in (("enac", (0.5, 1, 2)), ("reinforce", (0.5, 1, 2, 4)),
                                                      ("rwr", (0.25, 0.5, 1, 2))) for s in ss}),
    "few_rwr_std": dict(protocol="few", test=False, extend_edges=4, variants={
        f"rwr x{s:g}": ("rwr", {SIGMA_B: s}) for s in (1, 0.125, 0.0625, 0.03125, 0.015625, 0.0078125)} | {
        "rwr em_refit x1": ("rwr", {SIGMA_B: 1.0, "phase_b.strategy.adapt_std": True})}),
}
QUICK = {"seeds": 2, "phase_a.iterations": 2, "phase_a.samples": 2, "phase_b.iterations": 1, "phase_b.samples": 2,
         "phase_b.conditions": 2, "evaluation.num": 4, "evaluation.noise_scales": (3.0,)}


def candidates(name: str, methods) -> dict:
    """The study's candidates: the protocol's methods (with the study's fixed settings over theirs), or its
    variants (a method with other fixed settings each)."""
    from mjx_ballcup import method_params

    s = STUDIES[name]
    if "variants" in s:
        out = {}
        for label, (m, fix) in s["variants"].items():
            if m in methods:
                c = method_params.candidate(s["protocol"], m)
                out[label] = c._replace(changes=c.changes | fix)
        return out
    return {m: c._replace(changes=c.changes | s.get("fix", {}).get(m, {}))
            for m, c in method_params.candidates(s["protocol"], [m for m in s.get("methods", METHODS)
                                                                 if m in methods]).items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("studies", nargs="+", choices=list(STUDIES))
    p.add_argument("--root", default="results", help="the studies' folders: ROOT/strategies_STUDY")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS), help="a subset of the methods")
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import method_params, selection

    for name in args.studies:
        s = STUDIES[name]
        base = config_lib.default_config() if s.get("full") else method_params.base_config(s["protocol"])
        changes = TEST | s.get("changes", {}) | {"task.backend": args.backend} | (QUICK if args.quick else {})
        val = selection.Starts(**(VALIDATION | (dict(num=4, levels=(3.0,)) if args.quick else {})))
        cands = candidates(name, args.methods)
        if not cands:
            p.error(f"study {name}: none of --methods {' '.join(args.methods)} is among its candidates")
        selection.tune_and_test(config_lib.override(base, changes), cands,
                                out=os.path.join(args.root, f"strategies_{name}"), validation=val,
                                tune_seeds=1 if args.quick else 2, seeds=changes.get("seeds", 10),
                                extend_edges=1 if args.quick else s.get("extend_edges", 2), test=s.get("test", True),
                                start=None if s.get("phases") == "a" else method_params.START,
                                phases=s.get("phases", "both"), name=f"strategies_{name}",
                                log=lambda m: print(m, flush=True),
                                command=["python", "experiments/compare_strategies.py"]
                                + (argv if argv is not None else sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
