"""One configuration: a tree of frozen dataclasses with every default defined once, presets, a JSON round trip.

    Config
      seed, seeds            the run's seed; seeds > 1 runs seeds seed, seed+1, ... as one vmapped program
      task: TaskConfig       model, demonstration, reward sharpness, physics backend, perception, uncertain model
      primitive              kernels of the primitive and of the coupling, the PD coupling's gains, phase (b)'s start
      rollout: RolloutConfig control rate, horizon (static: a change recompiles)
      phase_a, phase_b       PhaseConfig: iterations, samples, starts per sample, noise, and the strategy
      evaluation             held-out starts of the final policy: how many, which noise levels, which seed

Noise levels: multiples of the paper's training stds (:mod:`mjx_ballcup.paper`). ``to_dict`` / ``from_dict`` (``save``
/ ``load``) round-trip through JSON exactly, naming any unknown or ill-typed field. Presets: :data:`PRESETS`.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Any

from mjx_ballcup import paper, perception, physics, strategies, uncertainty
from mjx_ballcup.coupling import GROUPS as PARAMETER_GROUPS  # a strategy's sigma: one std per group
from mjx_ballcup.rollout import RolloutConfig
from mjx_ballcup.seeds import TEST_SEED
from mjx_ballcup.strategies import power


class ConfigError(ValueError):
    """A configuration (file, dict or override) that is malformed; the message names the field."""


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    xml: str | None = None  # MJCF file; None: the shipped assets/ballcup.xml
    demonstration: str | None = None  # demonstration .npz; None: the shipped data/demonstration.npz
    alpha: float = paper.ALPHA  # reward sharpness, 1/m^2
    backend: str = physics.DEFAULT  # physics backend (physics.CHOICES; "auto": C MuJoCo on the CPU, else MJX)
    # what the coupling perceives of the ball (mjx_ballcup.perception); every one None: the simulator's exact ball
    # state each control step. Any one given (even 0) puts a camera and a tracker in the loop
    latency: float | None = None  # s, from a frame's sample time to its use (0 .. perception.MAX_LATENCY)
    ball_noise: float | None = None  # m, std of the imaged ball position per axis
    camera_rate: float | None = None  # Hz, frames per second (None with a camera: one frame per control step)
    frame_drop: float | None = None  # probability that a frame is lost
    tracker: tuple[float, ...] | None = None  # the tracker's (alpha, beta); None: (1, 1), finite differences
    # an uncertain model drawn per rollout (mjx_ballcup.uncertainty); any one given (even 0) draws one, none: nominal
    string_length_std: float | None = None  # m, std of the string's length
    ball_mass_std: float | None = None  # relative std of the ball's mass
    damping_std: float | None = None  # relative std of each arm joint's damping
    torque_noise: float | None = None  # std of each joint's torque noise per control step, a share of its limit
    friction_std: float | None = None  # each arm joint's dry friction: |normal| of this std, a share of its limit
    cup_radius_std: float | None = None  # m, std of the cup's inner radius (its walls move, its inertia follows)

    def __post_init__(self):
        if self.backend not in physics.CHOICES:
            raise ConfigError(f"task.backend must be one of {physics.CHOICES}, got {self.backend!r}")
        if not self.alpha > 0:
            raise ConfigError(f"task.alpha must be > 0, got {self.alpha}")
        limits = dict(latency=(0.0, perception.MAX_LATENCY), ball_noise=(0.0, perception.MAX_NOISE),
                      camera_rate=(perception.MIN_CAMERA_RATE, float("inf")), frame_drop=(0.0, 0.9),
                      **{n: (0.0, hi) for n, hi in uncertainty.LIMITS.items()})
        for name, (lo, hi) in limits.items():
            v = getattr(self, name)
            if v is not None and not lo <= v <= hi:
                raise ConfigError(f"task.{name} must be in {lo:g} .. {hi:g}, got {v}")
        bad = None if self.tracker is None else perception.tracker_error(self.tracker)
        if bad:
            raise ConfigError(f"task.tracker {bad}")

    @property
    def perceived(self) -> bool:
        """Whether a camera and a tracker stand between the ball and the coupling."""
        return any(getattr(self, n) is not None for n in perception.SETTINGS)

    @property
    def uncertain(self) -> bool:  # whether each rollout steps its own drawn model
        return any(getattr(self, n) is not None for n in uncertainty.SETTINGS)


@dataclasses.dataclass(frozen=True)
class PrimitiveConfig:
    num_kernels: int = 91  # N forcing kernels per cup DOF (the paper's choice)
    num_coupling_kernels: int = 11  # M <= N coupling kernels
    coupling_init: str = "hand"  # phase (b) starts from the PD coupling ("hand") or from zero coupling ("zero")
    # the PD coupling (coupling.hand_tuned): one gain for x and y (z uncoupled), or one per axis (x, y, z)
    hand_kp: float | tuple[float, ...] = 20.0  # position gain, m/s^2 per m
    hand_kd: float | tuple[float, ...] = 4.0  # velocity gain, m/s^2 per m/s
    hand_t_on: float = 0.0  # s, the coupling kernels centred before this are off

    def __post_init__(self):
        if self.num_kernels < 2:
            raise ConfigError(f"primitive.num_kernels must be >= 2, got {self.num_kernels}")
        if not 1 <= self.num_coupling_kernels <= self.num_kernels:
            raise ConfigError(f"primitive.num_coupling_kernels must be in 1..num_kernels ({self.num_kernels}), got "
                              f"{self.num_coupling_kernels}")
        for name in ("hand_kp", "hand_kd"):
            v = getattr(self, name)
            if isinstance(v, tuple) and len(v) == 1:  # one number given as a list (a CLI flag)
                object.__setattr__(self, name, float(v[0]))
            elif isinstance(v, tuple) and len(v) != 3:
                raise ConfigError(f"primitive.{name} must be a number or three numbers (x, y, z), got {list(v)}")
        if self.coupling_init not in ("hand", "zero"):
            raise ConfigError(f"primitive.coupling_init must be 'hand' or 'zero', got {self.coupling_init!r}")


@dataclasses.dataclass(frozen=True)
class PhaseConfig:
    iterations: int = 40
    samples: int = 1  # S strategy samples per iteration (1 with importance sampling: the paper's protocol)
    conditions: int = 1  # P perturbed starts per sample
    eval_conditions: int = 0  # E > 0: the mean policy runs on E fresh starts per iteration (not trials)
    # the ball's start perturbation, x the paper's training stds (0: the nominal start); two numbers LOW, HIGH: each
    # start's scale drawn uniformly between them (a mixture of start noises: mjx_ballcup.build.spread_noise)
    noise_scale: float | tuple[float, ...] = 0.0
    chunk_size: int = 256  # per-device rollouts vmapped at once
    common_starts: bool = True  # all samples of an iteration on the same P starts (common random numbers)
    strategy: Any = power.Config()  # one of the registered strategies' Config (mjx_ballcup.strategies)
    restarts: int = 1  # K > 1 (phase b): K runs per seed, the best on validation starts kept (mjx_ballcup.restarts)
    restart_starts: int = 1000  # the validation starts at the training noise that choose among a seed's K runs

    def __post_init__(self):
        for name in ("iterations", "samples", "conditions", "chunk_size", "restarts", "restart_starts"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_conditions < 0:
            raise ConfigError(f"eval_conditions must be >= 0, got {self.eval_conditions}")
        if isinstance(ns := self.noise_scale, tuple) and len(ns) == 1:  # one number given as a list (a CLI flag)
            object.__setattr__(self, "noise_scale", ns := float(ns[0]))
        if isinstance(ns, tuple) and len(ns) != 2 or not 0 <= self.noise_range[0] <= self.noise_range[1]:
            raise ConfigError(f"noise_scale must be a number >= 0, or two (LOW HIGH, 0 <= LOW <= HIGH: each start's "
                              f"scale drawn uniformly between them), got {list(ns) if isinstance(ns, tuple) else ns}")
        if getattr(self.strategy, "adapt_variance", False) and self.samples < 2:
            raise ConfigError("strategy.adapt_variance needs samples >= 2 (with one rollout per iteration the "
                              "adapted std is a random walk)")

    @property
    def noise_range(self) -> tuple[float, float]:  # (LOW, HIGH) of the starts' noise scale; LOW = HIGH: one scale
        return tuple(map(float, (ns[0], ns[-1]) if isinstance(ns := self.noise_scale, tuple) else (ns, ns)))

    @property
    def trials_per_iteration(self) -> int:
        return self.samples * self.conditions


# what the held-out evaluation measures (build.coupling_variant): no coupling, the PD with this configuration's
# primitive.hand_* gains (where phase (b) starts), the first-guess PD (kp 20, kd 4), TUNED_PD, the learned coupling
COUPLINGS = ("none", "hand", "first_guess_pd", "tuned_pd", "learned")


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    num: int = 200  # held-out starts per noise level and coupling
    noise_scales: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    # phase (a)'s w with no coupling / the first-guess PD / the tuned PD (TUNED_PD), and the learned policy (COUPLINGS;
    # "hand": the PD with primitive.hand_*, the tuned gains in the default preset)
    couplings: tuple[str, ...] = ("none", "first_guess_pd", "tuned_pd", "learned")
    seed: int = TEST_SEED  # held-out test starts (never used in training or in choosing a setting)

    def __post_init__(self):
        if self.num < 0:
            raise ConfigError(f"evaluation.num must be >= 0 (0: no evaluation), got {self.num}")
        if any(not s >= 0 for s in self.noise_scales):
            raise ConfigError(f"evaluation.noise_scales must be >= 0, got {self.noise_scales}")
        bad = [c for c in self.couplings if c not in COUPLINGS]
        if bad:
            raise ConfigError(f"evaluation.couplings must be among {', '.join(COUPLINGS)}, got {bad}")


MAX_SEED = 2**31 - 1  # seeds are 31-bit: jax.random.key of any of them, and JSON-exact


@dataclasses.dataclass(frozen=True)
class Config:
    seed: int = 0
    seeds: int = 1  # > 1: seeds seed .. seed+seeds-1 as one vmapped program per phase (phase b from seed's phase a)
    task: TaskConfig = TaskConfig()
    primitive: PrimitiveConfig = PrimitiveConfig()
    rollout: RolloutConfig = RolloutConfig()
    phase_a: PhaseConfig = PhaseConfig(iterations=40, samples=1, strategy=power.Config(sigma=(5.0, 0.0, 0.0)))
    phase_b: PhaseConfig = PhaseConfig(iterations=40, samples=15, conditions=16, noise_scale=1.0,
                                       strategy=power.Config(sigma=(2.0, 20.0, 4.0), reuse_history=False))
    evaluation: EvaluationConfig = EvaluationConfig()

    def __post_init__(self):
        if self.seeds < 1:
            raise ConfigError(f"seeds must be >= 1, got {self.seeds}")
        runs = self.seeds * self.phase_b.restarts  # learning seeds seed .. seed + runs - 1 (mjx_ballcup.restarts)
        if not 0 <= self.seed <= MAX_SEED - runs + 1:
            raise ConfigError(f"seed must be in 0 .. {MAX_SEED - runs + 1} (learning seeds seed .. seed + {runs - 1} "
                              f"are 31-bit), got {self.seed}")
        if not 0 <= self.evaluation.seed <= MAX_SEED:
            raise ConfigError(f"evaluation.seed must be in 0 .. {MAX_SEED}, got {self.evaluation.seed}")
        if self.phase_a.restarts != 1:
            raise ConfigError(f"phase_a.restarts must be 1 (restarts are phase (b)'s), got {self.phase_a.restarts}")
        if self.phase_b.restarts > 1 and self.phase_b.noise_range[0] != self.phase_b.noise_range[1]:
            raise ConfigError("phase_b.restarts > 1 chooses each seed's run at its one training noise: give one "
                              f"phase_b.noise_scale, not a mixture {list(self.phase_b.noise_scale)}")
        for phase in ("phase_a", "phase_b"):
            sigma = getattr(getattr(self, phase).strategy, "sigma", None)
            if isinstance(sigma, (tuple, list)) and len(sigma) != len(PARAMETER_GROUPS):
                raise ConfigError(f"{phase}.strategy.sigma takes {len(PARAMETER_GROUPS)} numbers, one per parameter "
                                  f"group ({', '.join(PARAMETER_GROUPS)}), got {len(sigma)}: {list(sigma)}")
        if (rate := self.task.camera_rate) is not None and rate > 1.0 / self.rollout.control_dt * (1 + 1e-6):
            raise ConfigError(f"task.camera_rate {rate:g} Hz is faster than the control rate "
                              f"({1.0 / self.rollout.control_dt:g} Hz, rollout.control_dt): at most one frame per "
                              "control step")

    def perception_params(self) -> perception.PerceptionParams | None:
        """The perception's traced numbers; None for the simulator's exact ball state."""
        return perception.params_of(self.task, self.rollout.control_dt) if self.task.perceived else None

    def model_params(self) -> uncertainty.ModelParams | None:
        """The uncertain model's traced stds (:func:`mjx_ballcup.uncertainty.params_of`); None: the nominal model."""
        return uncertainty.params_of(self.task) if self.task.uncertain else None


# The tuned PD coupling (kp, kd per axis x, y, z; t_on in s): experiments/robust.py's PD search (results/robust_pd/):
# CEM on training starts at 4x the paper's noise from three starts, then a local grid, scored on validation starts.
TUNED_PD = dict(hand_kp=(158.83352661132812, 56.56906509399414, 29.79288101196289), hand_kd=(0.0, 0.0, 0.0),
                hand_t_on=0.31692174077033997)


def robust_phase_b() -> PhaseConfig:
    """Phase (b) of the main job: from the tuned PD, the coupling only (w frozen), at 4x the training noise, the
    coupling's exploration std 300 for kappa and 15 for delta, 60 samples x 4 starts per iteration (the update over
    the best 10 of 60: a stronger selection than of 15 x 16 at the same trials); first on validation starts in the
    ablation from the earlier PD gains and again from the converged ones (results/robust_ablation)."""
    return PhaseConfig(iterations=20, samples=60, conditions=4, noise_scale=4.0,
                       strategy=power.Config(sigma=(0.0, 300.0, 15.0), reuse_history=False))


def default_config() -> Config:
    """The main job: imitation, phase (a) in the paper's protocol, phase (b) batched from the tuned PD coupling at
    4x the training noise. (``Config()`` keeps every field's own default: the PD coupling's first-guess gains and
    the batched phase (b) at 1x of the reproduction, ``experiments/reproduce.py``.)"""
    return dataclasses.replace(Config(), primitive=PrimitiveConfig(**TUNED_PD), phase_b=robust_phase_b())


# the realistic preset's task: a 60 Hz camera 20 ms late, 2 mm noise, 2 % lost frames; a model known roughly
REALISTIC = dict(latency=0.02, ball_noise=0.002, camera_rate=60.0, frame_drop=0.02, string_length_std=0.005,
                 ball_mass_std=0.05, damping_std=0.2)


def realistic_config() -> Config:
    """The main job under :data:`REALISTIC` perception and model (the ``realistic`` preset)."""
    return dataclasses.replace(default_config(), task=TaskConfig(**REALISTIC))


def paper_config() -> Config:
    """The paper's protocol in both phases: few rollouts per iteration, importance sampling over the history."""
    return dataclasses.replace(
        Config(), phase_b=PhaseConfig(iterations=100, samples=4, conditions=1, eval_conditions=8, noise_scale=1.0,
                                      strategy=power.Config(sigma=(2.0, 20.0, 4.0), reuse_history=True)))


def batched_config() -> Config:
    """Hundreds of rollouts per iteration, this iteration's rollouts only, in both phases."""
    return dataclasses.replace(
        Config(), phase_a=PhaseConfig(iterations=10, samples=16, strategy=power.Config(sigma=(5.0, 0.0, 0.0),
                                                                                       reuse_history=False)),
        phase_b=PhaseConfig(iterations=40, samples=7, conditions=8, noise_scale=1.0,
                            strategy=power.Config(sigma=(2.0, 20.0, 4.0), reuse_history=False)))


PRESETS = {"default": default_config, "paper": paper_config, "batched": batched_config, "realistic": realistic_config}


def preset(name: str) -> Config:
    try:
        return PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None


# ------------------------------------------------------------------------------------------ JSON round trip


def to_dict(cfg) -> dict:
    """A JSON-able dict of the tree; a strategy section carries its ``name``."""
    out = {}
    if isinstance(getattr(type(cfg), "name", None), str):  # a strategy's Config: its name is a ClassVar
        out["name"] = type(cfg).name
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def _coerce(where: str, hint, value):
    """``value`` as the type ``hint`` (int, float, bool, str, None, tuple[X, ...]), or a ConfigError."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        errors = []
        for opt in options:
            if opt is type(None):
                continue
            try:
                return _coerce(where, opt, value)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is tuple:
        (item, *_) = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        return tuple(_coerce(f"{where}[{i}]", item, v) for i, v in enumerate(value))
    exact = {bool: (lambda v: isinstance(v, bool), "true or false"), str: (lambda v: isinstance(v, str), "a string"),
             int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "a whole number")}
    if hint in exact:
        if not exact[hint][0](value):
            raise ConfigError(f"{where} must be {exact[hint][1]}, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        return float(value)
    raise ConfigError(f"{where}: unsupported field type {hint}")  # pragma: no cover


def from_dict(cls, data: dict, where: str = "config"):
    """Build ``cls`` (a config dataclass) from a dict as written by :func:`to_dict`; missing fields keep their
    defaults, unknown or ill-typed ones raise a :class:`ConfigError` naming them."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a JSON object, got {type(data).__name__}")
    hints, names = typing.get_type_hints(cls), {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    kwargs, defaults = {}, cls()
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        sub, default, value = f"{where}.{f.name}", getattr(defaults, f.name), data[f.name]
        if f.name == "strategy":
            if not isinstance(value, dict):
                raise ConfigError(f"{sub} must be a JSON object with a name, got {value!r}")
            body = dict(value)
            name = body.pop("name", getattr(default, "name", None))
            try:
                scls = strategies.config_class(name)
            except ValueError as exc:
                raise ConfigError(f"{sub}: {exc}") from None
            kwargs[f.name] = from_dict(scls, body, sub)
        elif dataclasses.is_dataclass(default):
            kwargs[f.name] = from_dict(type(default), value, sub)
        else:
            kwargs[f.name] = _coerce(sub, hints[f.name], value)
    try:
        return cls(**kwargs)
    except ValueError as exc:  # a ConfigError names its field already
        raise exc if isinstance(exc, ConfigError) else ConfigError(f"{where}: {exc}") from None


def save(cfg: Config, path: str) -> None:
    """``cfg`` as JSON at ``path``, written atomically (a reader, a kill midway, never leaves half a file)."""
    from mjx_ballcup import runfolder
    runfolder.write_json(path, to_dict(cfg))


def load(path: str) -> Config:
    """A Config from a JSON file (as written by :func:`save` or found in a run folder's config.json)."""
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise ConfigError(f"no config file at {path!r}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path!r} is not a readable JSON config: {exc}") from None
    return from_dict(Config, data, where=path)


def diff(a, b, prefix: str = "") -> dict:
    """{dotted field: (a's value, b's value)} where two configs differ."""
    def walk(x, y, p):
        out = {}
        for k in sorted(set(x) | set(y)):
            xv, yv = x.get(k), y.get(k)
            if isinstance(xv, dict) and isinstance(yv, dict):
                out.update(walk(xv, yv, f"{p}{k}."))
            elif xv != yv:
                out[f"{p}{k}"] = (xv, yv)
        return out

    return walk(to_dict(a), to_dict(b), prefix)


def leaves(cfg, prefix: str = "") -> dict:
    """{dotted path: (value, type hint)} of every settable field, strategy fields of every registered strategy
    included (as ``phase_x.strategy.FIELD``)."""
    out = {}
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        v, path = getattr(cfg, f.name), f"{prefix}{f.name}"
        if f.name == "strategy":
            out[f"{path}.name"] = (v.name, str)
            for mod in strategies.REGISTRY.values():
                shints = typing.get_type_hints(mod.Config)
                for sf in dataclasses.fields(mod.Config):
                    key = f"{path}.{sf.name}"
                    if key in out and key != f"{path}.name":
                        continue
                    cur = getattr(v, sf.name) if hasattr(v, sf.name) and type(v) is mod.Config else \
                        getattr(mod.Config(), sf.name)
                    out[key] = (cur, shints[sf.name])
        elif dataclasses.is_dataclass(v):
            out.update(leaves(v, f"{path}."))
        else:
            out[path] = (v, hints[f.name])
    return out


def override(cfg: Config, changes: dict) -> Config:
    """``cfg`` with dotted-path changes applied ({"phase_b.samples": 8, "phase_b.strategy.name": "cem"}).

    A strategy's name change restarts that section from the new strategy's defaults (keeping ``sigma``),
    then applies the section's other changes; a field the section's strategy does not have is an error.
    """
    data = to_dict(cfg)
    for path, value in sorted(changes.items(), key=lambda kv: not kv[0].endswith(".strategy.name")):
        parts = path.split(".")
        node = data
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"unknown setting {path!r}")
            node = node[p]
        last = parts[-1]
        if last == "name" and parts[-2] == "strategy":
            current = node.get("name") + (f":{node['algorithm']}" if node.get("name") == "evosax" else "")
            if value not in (node.get("name"), current):
                try:
                    new = to_dict(strategies.config_of(str(value)))
                except ValueError as exc:
                    raise ConfigError(f"{path}: {exc}") from None
                if "sigma" in node and "sigma" in new:
                    new["sigma"] = node["sigma"]
                node.clear()
                node.update(new)
            continue
        if last not in node:
            raise ConfigError(f"unknown setting {path!r}" + (
                f" for strategy {node.get('name')!r}" if parts[-2] == "strategy" else ""))
        node[last] = list(value) if isinstance(value, tuple) else value
    return from_dict(Config, data)
