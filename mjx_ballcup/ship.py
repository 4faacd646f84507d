"""Shipping a study's policy as package data: the median learning seed chosen on VALIDATION starts (never on the
test starts the study reports), then its policy and the study's test rows of it copied into
``mjx_ballcup/data/policies/NAME.npz`` with ``NAME.json`` (what it is, the study, the seed, the validation scores of
every seed, the test rows, the sha256, provenance).

``median_seed(out, value, validation)`` scores every learning seed of a sweep's value; ``ship_learned`` and
``ship_reference`` write a learned policy or a reference coupling (the tuned PD on the study's start policy).
"""

from __future__ import annotations

import hashlib
import os
import shutil

import numpy as np

from mjx_ballcup import build, coupling, evaluation, policyfile, provenance, report, runfolder, study
from mjx_ballcup import config as config_lib
from mjx_ballcup import store as store_lib

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "policies")


def _value_config(st: dict, value: int) -> config_lib.Config:
    """The config value ``value`` of a stored study ran with."""
    changes = next(v["changes"] for v in st["values"] if v["index"] == value)
    return config_lib.override(config_lib.from_dict(config_lib.Config, st["base"]),
                               {k: tuple(x) if isinstance(x, list) else x for k, x in changes.items()})


def median_seed(out: str, value: int, *, seed: int, num: int, levels, log=print) -> dict:
    """Each learning seed of value ``value`` of the sweep in ``out`` scored by its mean success over ``levels`` on
    ``num`` validation starts of ``seed`` (under the value's perception and model); the median seed (the lower of
    the two middle ones for an even count, ties by seed). Returns dict(seed, scores {seed: [per level]}, validation)."""
    st = report.read_study(out)
    cfg = _value_config(st, value)
    env, coupled = build.load_env(cfg), build.coupled_config(cfg)
    seeds = st["seeds"]
    params = []
    for s in seeds:
        coupled_s, p, _ = policyfile.load_policy(study.policy(out, value, s))
        if coupled_s != coupled:
            raise policyfile.PolicyFileError(f"{out}: seed {s}'s policy has another structure than the study's")
        params.append(p)
    rows = evaluation.success_by_level(env, coupled, cfg.rollout, params, [float(x) for x in levels], num, seed,
                                       backend=cfg.task.backend, perception=cfg.perception_params(),
                                       model=cfg.model_params())  # under the study's task, as its test rows
    scores = {s: [r["success_rate"] for r in rows if r["policy"] == i] for i, s in enumerate(seeds)}
    order = sorted(seeds, key=lambda s: (float(np.mean(scores[s])), s))
    chosen = order[(len(order) - 1) // 2]
    log(f"validation success per seed (mean over x{', x'.join(f'{x:g}' for x in levels)}): "
        + ", ".join(f"{s}: {100 * np.mean(scores[s]):.1f}" for s in seeds) + f"; median seed {chosen}")
    return dict(seed=chosen, scores={str(s): v for s, v in scores.items()},
                validation=dict(seed=int(seed), num=int(num), levels=[float(x) for x in levels]))


def _test_rows(out: str, value: int, which: str, seed) -> dict:
    rows = [r for r in store_lib.Store.read(out).rows() if r["kind"] == "eval" and r["value"] == value
            and r["coupling"] == which and r["seed"] == seed and r["iteration"] is None]
    if not rows:
        raise ValueError(f"{out}: no test rows of value {value}, coupling {which}, seed {seed}")
    rows.sort(key=lambda r: r["level"])
    return dict(test_seed=rows[0]["test_seed"], rows=[dict(noise_scale=r["level"], n=r["num"], successes=r["successes"],
                                                           success_rate=r["success_rate"]) for r in rows])


def _write(name: str, src: str, what: str, out: str, extra: dict, folder: str) -> str:
    if folder == DATA and name not in policyfile.SHIPPED:
        raise policyfile.PolicyFileError(f"{name!r} is not a shipped policy's name ({', '.join(policyfile.SHIPPED)})")
    os.makedirs(folder, exist_ok=True)
    dst = os.path.join(folder, f"{name}.npz")
    if os.path.abspath(src) != os.path.abspath(dst):
        shutil.copyfile(src, dst)
    coupled, _, meta = policyfile.load_policy(dst)
    structure = dict(num_kernels=coupled.dmp.num_kernels, num_dofs=coupled.dmp.num_dofs, alpha_h=coupled.dmp.alpha_h,
                     alpha_g=coupled.dmp.alpha_g, beta_g=coupled.dmp.beta_g, overlap=coupled.dmp.overlap,
                     num_coupling_kernels=coupled.num_coupling_kernels, external_dims=coupled.external_dims,
                     control_dt=coupled.control_dt, substeps=coupled.substeps)
    made = runfolder.read_json(os.path.join(out, "meta.json"), {}) or {}
    with open(dst, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    runs = [dict(date=i.get("date"), git_commit=i.get("git_commit"), command=" ".join(i.get("command") or []))
            for i in made.get("invocations", [])]
    rec = dict(name=name, what=what, study=os.path.relpath(out), sha256=digest, **extra, policy_meta=meta,
               structure=structure, shipped_at=provenance.meta()["git_commit"], made_by=runs)
    runfolder.write_json(dst[:-len(".npz")] + ".json", rec)
    return dst


def ship_learned(out: str, value: int, name: str, *, validation: dict, what: str, folder: str = DATA,
                 log=print) -> dict:
    """The median seed of value ``value`` on ``validation`` (dict seed, num, levels) shipped as ``name`` (into
    ``folder``: the package's data by default); the choice also written to ``out/shipped.json``. Returns the
    shipped policy's record."""
    choice = median_seed(out, value, log=log, **validation)
    runfolder.write_json(os.path.join(out, "shipped.json"), dict(name=name, value=value, **choice))
    _write(name, study.policy(out, value, choice["seed"]), what, out,
           dict(value=value, seed=choice["seed"], validation=choice["validation"], validation_scores=choice["scores"],
                test=_test_rows(out, value, "learned", choice["seed"])), folder)
    return runfolder.read_json(os.path.join(folder, f"{name}.json"))


def ship_reference(out: str, value: int, which: str, name: str, *, start: str, what: str, folder: str = DATA) -> dict:
    """The reference coupling ``which`` ('tuned_pd', ...) of the sweep's value on its start policy (a shipped
    name or file: its w, ybar refitted as the study's phase (b) starts) shipped as ``name``, with the study's test
    rows of it."""
    cfg = _value_config(report.read_study(out), value)
    env, coupled = build.load_env(cfg), build.coupled_config(cfg)
    _, p_start, _ = policyfile.load_policy(start)
    weights, prim = build.phase_b_start(env, cfg, coupled, p_start, log=None)
    params = build.evaluation_variants(cfg, coupled, p_start.weights, coupling.PolicyParams(weights, prim), [which])
    gains = build.hand_gains(cfg) if which == "hand" else build.tuned_pd_gains() if which == "tuned_pd" else None
    gains = None if gains is None else {k: list(v) if isinstance(v, tuple) else v for k, v in gains.items()}
    tmp = os.path.join(out, f".{name}.npz")
    policyfile.save_policy(tmp, coupled, params[which], dict(coupling=which, gains=gains, base_policy=start))
    try:
        _write(name, tmp, what, out, dict(value=value, test=_test_rows(out, value, which, None)), folder)
    finally:
        os.remove(tmp)
    return runfolder.read_json(os.path.join(folder, f"{name}.json"))
