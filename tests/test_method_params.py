"""The methods' presets (mjx_ballcup.method_params) against the evidence they came from: the candidates the
committed comparisons ran with and the values their validation chose (their choice.json)."""

import json
import pathlib

import numpy as np
import pytest

from mjx_ballcup import config as config_lib
from mjx_ballcup import method_params as mp

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results"


@pytest.mark.parametrize("protocol", ["batched", "few", "a"])
def test_the_presets_are_the_candidates_and_choices_of_the_committed_studies(protocol):
    """The study's choice.json names every candidate's fixed settings, searched field and grid, and the choice."""
    chosen = json.loads((RESULTS / f"strategies_{protocol}" / "choice.json").read_text())
    assert set(chosen) == set(mp.METHODS)
    for m, c in chosen.items():
        want = mp.candidate(protocol, m)
        assert c["changes"] == {k: list(v) if isinstance(v, tuple) else v for k, v in want.changes.items()}, m
        assert (c["field"], c["grid"]) == (want.field, list(want.grid)) and c["chosen"] == mp.TUNED[protocol][m], m


def test_a_tuned_config_holds_the_chosen_value():
    base = mp.base_config("batched")
    assert (base.phase_b.iterations, base.phase_b.samples, base.phase_b.conditions) == (10, 24, 4)
    cem = mp.tuned_config("cem", "batched").phase_b.strategy
    assert cem.name == "cem" and cem.elite_fraction == 0.1
    np.testing.assert_allclose(cem.sigma, [0.5 * s for s in base.phase_b.strategy.sigma])
    rwr = mp.tuned_config("rwr", "few").phase_b.strategy  # a fixed std scale and the searched beta
    assert rwr.beta == 1280.0 and rwr.utility == "return"
    np.testing.assert_allclose(rwr.sigma, [0.0625 * s for s in base.phase_b.strategy.sigma])
    rwr = mp.tuned_config("rwr", "batched").phase_b.strategy  # (the std study's x0.25)
    assert rwr.beta == 1280.0
    np.testing.assert_allclose(rwr.sigma, [0.25 * s for s in base.phase_b.strategy.sigma])
    a = mp.tuned_config("reinforce", "a")
    assert a.phase_a.strategy.learning_rate == 1.0 and a.phase_a.samples == 8
    assert a.task.demonstration == "demonstration_far"
    with pytest.raises(config_lib.ConfigError, match="unknown method 'ppo'"):
        mp.candidate("batched", "ppo")
    with pytest.raises(config_lib.ConfigError, match="unknown protocol"):
        mp.base_config("tiny")
