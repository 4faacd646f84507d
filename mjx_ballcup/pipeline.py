"""The paper's pipeline (DESIGN §1): imitation -> PoWER on w (nominal) -> ybar -> PoWER on the coupling.

Also the policy file (``policy.npz``) and the evaluation of a policy over perturbed initial conditions.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import coupling, dmp, imitation
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib


def imitate(coupled: coupling.CoupledConfig, demo: demo_lib.DemoData):
    """Bootstrapped imitation of the demonstration (gbar on ball - cup first, then the cup primitive),
    over the whole recording (movement and catch), so the primitive's phase spans the episode."""
    return imitation.fit_coupled(coupled, demo.time, demo.cup, demo.ball)


def refit_ybar(coupled: coupling.CoupledConfig, primitive: coupling.Primitive, traj: rollout_lib.Trajectory,
               duration: float | None = None) -> coupling.Primitive:
    """The expected course of y from a (successful) rollout: gbar fitted to its ball - cup path."""
    t = np.asarray(traj.time, np.float64)
    y = np.asarray(traj.ball_pos, np.float64) - np.asarray(traj.cup_pos, np.float64)
    if duration is not None:
        keep = t <= duration + 1e-9
        t, y = t[keep], y[keep]
    cfg = dataclasses.replace(coupled.dmp, num_dofs=coupled.external_dims)
    ybar = imitation.fit(cfg, [(t, y)], control_dt=coupled.control_dt)
    return primitive._replace(ybar=ybar._replace(tau=primitive.cup.tau))


def coupling_variant(coupled, primitive, weights: coupling.CoupledWeights, which: str, **gains):
    """The same w with no coupling ('none'), the hand-tuned one ('hand'), or as given ('learned')."""
    if which == "none":
        return coupling.zero_coupling(coupled, weights.w)
    if which == "hand":
        return coupling.hand_tuned(coupled, primitive, weights.w, **gains)
    if which == "learned":
        return weights
    raise ValueError(f"coupling must be none, hand or learned, got {which!r}")


# ------------------------------------------------------------------------------------------------ policy files


def save_policy(path: str, coupled: coupling.CoupledConfig, params: coupling.PolicyParams, meta: dict | None = None):
    arrays = {}
    for group, tree in (("weights", params.weights), ("cup", params.primitive.cup), ("ybar", params.primitive.ybar)):
        for k, v in tree._asdict().items():
            arrays[f"{group}.{k}"] = np.asarray(v)
    config = dict(num_kernels=coupled.dmp.num_kernels, num_dofs=coupled.dmp.num_dofs,
                  alpha_h=coupled.dmp.alpha_h, alpha_g=coupled.dmp.alpha_g, beta_g=coupled.dmp.beta_g,
                  overlap=coupled.dmp.overlap, num_coupling_kernels=coupled.num_coupling_kernels,
                  external_dims=coupled.external_dims, control_dt=coupled.control_dt, substeps=coupled.substeps)
    np.savez(path, config=json.dumps(config), meta=json.dumps(meta or {}), **arrays)


class PolicyFileError(ValueError):
    """A policy file that is missing, unreadable or inconsistent."""


def load_policy(path: str):
    """Returns (CoupledConfig, PolicyParams, meta)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            config = json.loads(str(f["config"]))
            meta = json.loads(str(f["meta"]))
            arrays = {k: np.asarray(f[k]) for k in f.files if "." in k}
    except FileNotFoundError:
        raise PolicyFileError(f"no policy file at {path!r}") from None
    except (OSError, ValueError, KeyError, json.JSONDecodeError, EOFError) as exc:
        raise PolicyFileError(f"{path!r} is not a readable policy file: {exc}") from exc
    try:
        dcfg = dmp.DMPConfig(**{k: config[k] for k in ("num_kernels", "num_dofs", "alpha_h", "alpha_g", "beta_g",
                                                           "overlap")})
        coupled = coupling.CoupledConfig(dmp=dcfg, num_coupling_kernels=config["num_coupling_kernels"],
                                         external_dims=config["external_dims"], control_dt=config["control_dt"],
                                         substeps=config["substeps"])
        get = lambda cls, group: cls(**{k: jnp.asarray(arrays[f"{group}.{k}"]) for k in cls._fields})
        weights = get(coupling.CoupledWeights, "weights")
        prim = coupling.Primitive(cup=get(dmp.DMPParams, "cup"), ybar=get(dmp.DMPParams, "ybar"))
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyFileError(f"{path!r} lacks a field of a policy or has a bad config: {exc}") from exc
    n, k, m, dy = dcfg.num_kernels, dcfg.num_dofs, coupled.num_coupling_kernels, coupled.external_dims
    expect = {"w": (n, k), "kappa": (m, k, dy), "delta": (m, k, dy)}
    for name, shape in expect.items():
        if getattr(weights, name).shape != shape:
            raise PolicyFileError(f"{path!r}: {name} has shape {getattr(weights, name).shape}, expected {shape}")
    for leaf in jax.tree.leaves((weights, prim)):
        if not np.all(np.isfinite(np.asarray(leaf))):
            raise PolicyFileError(f"{path!r} contains NaN or inf parameters")
    return coupled, coupling.PolicyParams(weights, prim), meta


# ------------------------------------------------------------------------------------------------- evaluation


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def make_evaluator(env, coupled, horizon: int, sharding=None, chunk_size: int = 256):
    """jitted (PolicyParams, keys (B,), TaskParams) -> TaskSignals (B,), the policy shared by the batch."""
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=horizon)
    ro = rollout_lib.make_rollout(env, coupling.make_policy(coupled), rcfg)

    @jax.jit
    def evaluate(params, keys, task):
        data = jax.vmap(lambda k: env_lib.reset(k, env, task))(keys)

        def single(d):
            traj, _ = ro(params, d)
            return rollout_lib.signals(env, traj, task.alpha)

        return rollout_lib.map_batch(single, data, sharding=sharding, chunk_size=chunk_size)

    return evaluate
