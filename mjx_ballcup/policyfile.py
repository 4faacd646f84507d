"""The policy file (``policy.npz``): the coupled primitive's structure and numbers, written and read back with every
field checked (shapes, finiteness, physically meaningful bounds); :class:`PolicyFileError` names what is wrong.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import coupling, dmp
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import env as env_lib

# the policies the package ships (mjx_ballcup/data/policies/NAME.npz, each with NAME.json: where it was made, by
# which commands and commit, its test rows where the study measured them)
SHIPPED = ("robust_learned", "robust_tuned_pd", "reproduce_a_hand", "reproduce_b_best", "reproduce_b_robust",
           "reproduce_b_batched", "realistic_learned", "realistic_tuned_pd")


def shipped(name: str) -> str:
    """The path of the shipped policy ``name`` (:data:`SHIPPED`); PolicyFileError naming the known ones."""
    if name not in SHIPPED:
        raise PolicyFileError(f"no shipped policy {name!r}; the package ships {', '.join(SHIPPED)}")
    return os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "policies", f"{name}.npz")


def resolve(policy: str) -> str:
    """A policy file's path as given, or a shipped policy's by its name (when no such file exists)."""
    if not os.path.exists(policy) and policy in SHIPPED:
        return shipped(policy)
    return policy


class PolicyFileError(ValueError):
    """A policy file that is missing, unreadable or inconsistent."""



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



def load_policy(path: str):
    """Returns (CoupledConfig, PolicyParams, meta); ``path`` a policy file or a shipped policy's name."""
    path = resolve(path) if isinstance(path, str) else path
    try:
        with np.load(path, allow_pickle=False) as f:
            config = json.loads(str(f["config"]))
            meta_ = json.loads(str(f["meta"]))
            arrays = {k: np.asarray(f[k]) for k in f.files if "." in k}
    except FileNotFoundError:
        raise PolicyFileError(f"no policy file at {path!r}") from None
    except Exception as exc:  # noqa: BLE001 - zipfile, pickle refusal, JSON, ...: all one message
        raise PolicyFileError(f"{path!r} is not a readable policy file ({demo_lib.npz_problem(exc)})") from None
    bad = [k for k, v in arrays.items() if v.dtype.kind not in "fiu"]
    if bad:
        raise PolicyFileError(f"{path!r}: {', '.join(bad)} must hold real numbers, not {arrays[bad[0]].dtype}")
    if not isinstance(config, dict):
        raise PolicyFileError(f"{path!r}: its config is not a JSON object")
    dt, sub = config.get("control_dt"), config.get("substeps")
    if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
        raise PolicyFileError(f"{path!r}: control_dt must be a positive number of seconds, got {dt!r}")
    if not (isinstance(sub, int) and not isinstance(sub, bool) and sub >= 1):
        raise PolicyFileError(f"{path!r}: substeps must be a whole number >= 1, got {sub!r}")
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
        raise PolicyFileError(f"{path!r} lacks a field of a policy or has a bad config: {exc}") from None
    n, k, m, dy = dcfg.num_kernels, dcfg.num_dofs, coupled.num_coupling_kernels, coupled.external_dims
    expect = {"w": (n, k), "kappa": (m, k, dy), "delta": (m, k, dy)}
    for name, shape in expect.items():
        if getattr(weights, name).shape != shape:
            raise PolicyFileError(f"{path!r}: {name} has shape {getattr(weights, name).shape}, expected {shape}")
    dmp_shapes = dict(w=(n, k), start=(k,), goal=(k,), amp=(k,), tau=())
    for group in ("cup", "ybar"):
        for name, shape in dmp_shapes.items():
            got = getattr(getattr(prim, group), name).shape
            if got != shape:
                raise PolicyFileError(f"{path!r}: {group}.{name} has shape {got}, expected {shape}")
    for leaf in jax.tree.leaves((weights, prim)):
        if not np.all(np.isfinite(np.asarray(leaf))):
            raise PolicyFileError(f"{path!r} contains NaN or inf parameters")
    check_physical(coupling.PolicyParams(weights, prim), where=repr(path))
    return coupled, coupling.PolicyParams(weights, prim), meta_



# bounds of a physically meaningful policy: imitation and learning here give weights up to ~7e3 (ybar's forcing
# weights) and coupling gains up to ~2e3, positions within ~1.2 m of the base; 1e6 and 5 m leave a wide margin and
# still refuse a policy whose numbers can only saturate every torque (1e30 weights, w x 1e4)
MAX_WEIGHT = 1e6



MAX_POSITION = env_lib.MAX_POSITION  # m, |start|, |goal| of a DMP in world coordinates



def check_physical(params: coupling.PolicyParams, where: str = "policy") -> None:
    """Refuse non-physical parameters with a PolicyFileError naming the field: tau <= 0, a weight beyond
    MAX_WEIGHT, a start or goal beyond MAX_POSITION."""
    for group, tree in (("weights", params.weights), ("cup", params.primitive.cup), ("ybar", params.primitive.ybar)):
        for k, v in tree._asdict().items():
            v = np.asarray(v)
            if k == "tau" and not np.all(v > 0):
                raise PolicyFileError(f"{where}: {group}.tau = {v} must be > 0 (the primitive's duration)")
            if k in ("start", "goal") and np.max(np.abs(v), initial=0) > MAX_POSITION:
                raise PolicyFileError(f"{where}: {group}.{k} reaches {np.max(np.abs(v)):.3g} m, beyond "
                                      f"{MAX_POSITION:g} m of the arm's base: not a position the arm can reach")
            if k in ("w", "kappa", "delta") and np.max(np.abs(v), initial=0) > MAX_WEIGHT:
                raise PolicyFileError(f"{where}: {group}.{k} has a weight of {np.max(np.abs(v)):.3g}, beyond "
                                      f"{MAX_WEIGHT:g}: such a policy only saturates the torques")

