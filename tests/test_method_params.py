"""The methods' presets (mjx_ballcup.method_params) against the evidence they came from: the method tables the
committed comparisons ran with (their meta.json) and the values their validation chose (their test tables)."""

import json
import pathlib

import numpy as np
import pytest

from mjx_ballcup import config as config_lib
from mjx_ballcup import method_params as mp

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results"
HP = {"sigma": "sigma_scale", "learning_rate": "learning_rate", "beta": "beta"}


@pytest.mark.parametrize("protocol", ["batched", "a"])
def test_the_presets_are_the_candidates_and_choices_of_the_committed_studies(protocol):
    """The study's choice.json names every candidate's fixed settings, searched field and grid, and the choice."""
    chosen = json.loads((RESULTS / f"strategies_{protocol}" / "choice.json").read_text())
    assert set(chosen) == set(mp.METHODS)
    for m, c in chosen.items():
        want = mp.candidate(protocol, m)
        assert c["changes"] == {k: list(v) if isinstance(v, tuple) else v for k, v in want.changes.items()}, m
        assert (c["field"], c["grid"]) == (want.field, list(want.grid)) and c["chosen"] == mp.TUNED[protocol][m], m


def _evidence(protocol):
    """(the method table recorded in meta.json, {method: the chosen value}) of the earlier script's study."""
    record = json.loads((RESULTS / "compare_legacy" / "records.json").read_text())["few"]  # its meta.json, ...
    meta, test = record["meta"], record["test"]
    return meta["methods"], {m: v["value"] for m, v in test.items() if m != "tuned_pd"}


@pytest.mark.parametrize("protocol", ["few"])
def test_the_presets_are_the_tables_and_choices_of_the_earlier_study(protocol):
    table, chosen = _evidence(protocol)
    assert set(table) == set(mp.METHODS) and mp.TUNED[protocol] == chosen
    ph = "phase_a" if protocol == "a" else "phase_b"
    for m in mp.METHODS:
        c = mp.candidate(protocol, m)
        fixed = {k.split(".")[-1]: v for k, v in c.changes.items() if not k.endswith(".name")}
        fixed = {("sigma_scale" if k == "sigma" else k): v for k, v in fixed.items()}
        assert fixed == table[m]["settings"] and list(c.grid) == table[m]["grid"], m
        assert HP[c.field.split(".")[-1]] == table[m]["hp"] and c.changes[f"{ph}.strategy.name"] == m


def test_a_tuned_config_holds_the_chosen_value():
    base = mp.base_config("batched")
    assert (base.phase_b.iterations, base.phase_b.samples, base.phase_b.conditions) == (10, 24, 4)
    cem = mp.tuned_config("cem", "batched").phase_b.strategy
    assert cem.name == "cem" and cem.elite_fraction == 0.1
    np.testing.assert_allclose(cem.sigma, [1.0 * s for s in base.phase_b.strategy.sigma])
    rwr = mp.tuned_config("rwr", "few").phase_b.strategy  # a fixed std scale and the searched beta
    assert rwr.beta == 5120.0 and rwr.utility == "return"
    np.testing.assert_allclose(rwr.sigma, [0.0625 * s for s in base.phase_b.strategy.sigma])
    a = mp.tuned_config("reinforce", "a")
    assert a.phase_a.strategy.learning_rate == 1.0 and a.phase_a.samples == 8
    assert a.task.demonstration == "demonstration_far"
    with pytest.raises(config_lib.ConfigError, match="unknown method 'ppo'"):
        mp.candidate("batched", "ppo")
    with pytest.raises(config_lib.ConfigError, match="unknown protocol"):
        mp.base_config("tiny")
