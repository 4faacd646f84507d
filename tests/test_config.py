"""The configuration tree: one home per default, presets, an exact JSON round trip, clear errors."""

import dataclasses
import json

import numpy as np
import pytest

from mjx_ballcup import config as config_lib
from mjx_ballcup import env as env_lib
from mjx_ballcup.store import Store
from mjx_ballcup.strategies import cem, power


@pytest.mark.parametrize("name", list(config_lib.PRESETS))
def test_presets_round_trip_through_json_exactly(name, tmp_path):
    cfg = config_lib.preset(name)
    assert config_lib.from_dict(config_lib.Config, json.loads(json.dumps(config_lib.to_dict(cfg)))) == cfg
    path = tmp_path / "c.json"
    config_lib.save(cfg, str(path))
    assert config_lib.load(str(path)) == cfg


def test_the_presets_are_the_protocols():
    d, p, b = config_lib.default_config(), config_lib.paper_config(), config_lib.batched_config()
    assert d.phase_a.samples == 1 and d.phase_a.strategy.reuse_history  # the paper's phase (a)
    assert p.phase_b.samples == 4 and p.phase_b.conditions == 1 and p.phase_b.strategy.reuse_history
    assert b.phase_a.samples == 16 and not b.phase_a.strategy.reuse_history and b.phase_b.trials_per_iteration == 56
    assert d.phase_b.noise_scale == 4.0 and d.task.alpha == env_lib.ALPHA  # the main job: robust phase (b)
    assert d.phase_b == config_lib.robust_phase_b() and d.phase_b.strategy.sigma[0] == 0.0  # the coupling only
    assert d.primitive == config_lib.PrimitiveConfig(**config_lib.TUNED_PD)  # from the tuned PD coupling
    assert p.phase_b.noise_scale == 1.0 and p.primitive.hand_kp == 20.0  # the paper's protocol, first-guess gains
    assert set(config_lib.diff(config_lib.Config(), p)) == {
        "phase_b.conditions", "phase_b.eval_conditions", "phase_b.iterations", "phase_b.samples",
        "phase_b.strategy.reuse_history"}


def test_the_paper_noise_is_defined_once():
    t = env_lib.noise(2.0)
    assert float(t.pos_std) == pytest.approx(2 * env_lib.PAPER_POS_STD) and float(t.vel_std) == pytest.approx(0.2)
    assert env_lib.PAPER_POS_STD == 0.01 and env_lib.PAPER_VEL_STD == 0.1 and env_lib.ALPHA == 1e4


def test_overrides_and_strategy_switch():
    cfg = config_lib.override(config_lib.default_config(), {"phase_b.strategy.name": "cem", "seed": 3})
    assert isinstance(cfg.phase_b.strategy, cem.Config) and cfg.phase_b.strategy.sigma == (0.0, 300.0, 15.0)
    assert isinstance(cfg.phase_a.strategy, power.Config) and cfg.seed == 3
    back = config_lib.from_dict(config_lib.Config, json.loads(json.dumps(config_lib.to_dict(cfg))))
    assert back == cfg


@pytest.mark.parametrize("data, message", [
    ({"phase_b": {"samples": 0}}, "samples must be >= 1"),
    ({"phase_b": {"samples": 2.5}}, "phase_b.samples must be a whole number"),
    ({"phase_b": {"noise_scale": "big"}}, "phase_b.noise_scale must be a number"),
    ({"phase_b": {"strategy": {"name": "power", "elite_fraction": 0.1}}}, "unknown field(s) elite_fraction"),
    ({"phase_b": {"strategy": {"name": "nope"}}}, "unknown strategy 'nope'"),
    ({"task": {"backend": "bullet"}}, "task.backend"),
    ({"tasks": {}}, "unknown field(s) tasks"),
    ({"evaluation": {"couplings": ["none", "pd"]}}, "couplings"),
    ({"rollout": {"horizon": 1}}, "horizon"),
    ({"phase_a": {"strategy": {"name": "power", "sigma": [1, -1, 0]}}}, "sigma"),
    ({"primitive": {"hand_kp": [1, 2]}}, "primitive.hand_kp must be a number or three numbers"),
    ({"primitive": {"hand_kd": "x"}}, "primitive.hand_kd"),
])
def test_bad_configs_name_the_field(data, message):
    with pytest.raises(config_lib.ConfigError, match=None) as exc:
        config_lib.from_dict(config_lib.Config, data)
    assert message in str(exc.value)


def test_pd_gains_are_one_number_or_one_per_axis():
    cfg = config_lib.override(config_lib.default_config(), {"primitive.hand_kp": [190, 350, 30],
                                                            "primitive.hand_kd": [3]})
    assert cfg.primitive.hand_kp == (190.0, 350.0, 30.0) and cfg.primitive.hand_kd == 3.0  # [x]: the number x
    assert config_lib.from_dict(config_lib.Config, json.loads(json.dumps(config_lib.to_dict(cfg)))) == cfg


def test_config_is_frozen_and_hashable():
    cfg = config_lib.default_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1
    assert hash(cfg) == hash(config_lib.default_config())


def test_auto_physics_is_c_mujoco_on_the_cpu_and_mjx_elsewhere(monkeypatch):
    import jax

    from mjx_ballcup import physics

    assert config_lib.default_config().task.backend == config_lib.Config().task.backend == physics.DEFAULT == "auto"
    on_cpu = jax.default_backend() == "cpu"
    assert physics.resolve("auto") == ("c" if on_cpu else "mjx") and physics.shardable("auto") != on_cpu
    assert physics.resolve("mjx") == "mjx" and physics.resolve("c") == "c"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert physics.resolve("auto") == "mjx" and physics.shardable("auto")
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert physics.resolve("auto") == "c" and not physics.shardable("auto")
    with pytest.raises(ValueError, match="unknown physics backend 'bullet'; known: auto, mjx, c"):
        physics.resolve("bullet")


def test_the_tuned_pd_gains_are_the_searchs_choice():
    """TUNED_PD is typed into the config; it must be the gains the converged PD search chose
    (results/robust_pd/pd_search.json): the incumbent it was compared with, kept, or the candidate that beat it."""
    import json
    import os

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results", "robust_pd",
                        "pd_search.json")
    rec = json.load(open(path))
    typed = config_lib.TUNED_PD
    flat = lambda g: np.float32([*g["kp"], *g["kd"], g["t_on"]])  # noqa: E731
    np.testing.assert_array_equal(flat(dict(kp=typed["hand_kp"], kd=typed["hand_kd"], t_on=typed["hand_t_on"])),
                                  flat(rec["gains"]))
    from mjx_ballcup import tuning

    if rec["choice"]["source"] == "incumbent":  # the search's incumbent, or after added runs the earlier choice
        earlier = rec.get("earlier_choices")
        np.testing.assert_array_equal(flat(earlier[-1]["gains"] if earlier else rec["incumbent"]), flat(rec["gains"]))
        assert not rec["choice"]["margin"] > tuning.MARGIN_SE * rec["choice"]["paired_se"]  # the rule that kept it
    assert len(rec["runs"]) == rec["restarts"] >= 3  # converged: every run's mean scored on validation each iteration
    # the search's budget is at least the learner's tuning budget, in training rollouts and in all: the robust
    # ablation's phase-(b) trials of every variant and seed, and its validation rollouts (starts x levels x runs)
    abl = Store.read(os.path.join(os.path.dirname(path), "..", "robust_ablation")).fixed
    base = config_lib.from_dict(config_lib.Config, abl["base"])
    cfgs = [config_lib.override(base, v["changes"]) for v in abl["values"]]
    learner = dict(training=sum(c.phase_b.iterations * c.phase_b.samples * c.phase_b.conditions for c in cfgs)
                   * len(abl["seeds"]), validation=len(cfgs) * len(abl["seeds"]) * abl["num"] * 3)  # 3x, 4x, 5x
    spent = tuning.rollouts_spent(rec)
    assert spent == rec["rollouts"] and spent["training"] >= learner["training"]
    assert sum(spent.values()) >= sum(learner.values()), (spent, learner)
    assert all(len(r["history"]) == rec["iterations"] and all("validation_success" in h for h in r["history"])
               for r in rec["runs"])
