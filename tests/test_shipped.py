"""The policies the package ships: each loads, is the file its provenance names (sha256), and the numbers its
provenance quotes are the study's (results/robust/test.json)."""

import hashlib
import json
import os

import pytest

from mjx_ballcup import config as config_lib
from mjx_ballcup import policyfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("name", policyfile.SHIPPED)
def test_a_shipped_policy_loads_and_is_the_file_its_provenance_names(name):
    path = policyfile.shipped(name)
    prov = json.load(open(path[:-len(".npz")] + ".json"))
    assert prov["name"] == name and prov["sha256"] == hashlib.sha256(open(path, "rb").read()).hexdigest()
    coupled, params, meta = policyfile.load_policy(name)  # by its name, as the CLI's --policy takes it
    assert meta == prov["policy_meta"] and coupled.dmp.num_kernels == prov["structure"]["num_kernels"]
    assert os.path.isdir(os.path.join(ROOT, prov["study"])), prov["study"]


def test_the_quoted_test_rows_are_the_studys():
    test = json.load(open(os.path.join(ROOT, "results", "robust", "test.json")))
    learned = json.load(open(policyfile.shipped("robust_learned")[:-4] + ".json"))["test"]
    pd = json.load(open(policyfile.shipped("robust_tuned_pd")[:-4] + ".json"))["test"]
    assert learned["test_seed"] == pd["test_seed"] == test["seed"]
    seed0 = [r for r in test["learned"] if r["policy"] == test["median_seed"]]
    assert [r["success_rate"] for r in learned["rows"]] == [r["success_rate"] for r in seed0]
    assert [r["success_rate"] for r in pd["rows"]] == [r["success_rate"] for r in test["baselines"]["tuned_pd"]]


def test_the_tuned_pd_policy_carries_the_configs_tuned_gains():
    meta = policyfile.load_policy("robust_tuned_pd")[2]
    assert tuple(meta["gains"]["kp"]) == config_lib.TUNED_PD["hand_kp"]
    assert tuple(meta["gains"]["kd"]) == config_lib.TUNED_PD["hand_kd"]
    assert meta["gains"]["t_on"] == config_lib.TUNED_PD["hand_t_on"]


def test_an_unknown_shipped_name_lists_the_known_ones():
    with pytest.raises(policyfile.PolicyFileError, match="the package ships robust_learned"):
        policyfile.shipped("robust")
