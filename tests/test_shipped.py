"""The policies the package ships: each loads, is the file its provenance names (sha256), and the numbers its
provenance quotes are the study's (results/robust_final, results/realistic_final: their stores' test rows,
shipped.json's median seed)."""

import hashlib
import json
import os

import numpy as np
import pytest

from mjx_ballcup import config as config_lib
from mjx_ballcup import policyfile, provenance, seeds
from mjx_ballcup import store as store_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("name", policyfile.SHIPPED)
def test_a_shipped_policy_loads_and_is_the_file_its_provenance_names(name):
    path = policyfile.shipped(name)
    prov = json.load(open(path[:-len(".npz")] + ".json"))
    assert prov["name"] == name and prov["sha256"] == hashlib.sha256(open(path, "rb").read()).hexdigest()
    coupled, params, meta = policyfile.load_policy(name)  # by its name, as the CLI's --policy takes it
    assert meta == prov["policy_meta"] and coupled.dmp.num_kernels == prov["structure"]["num_kernels"]
    assert os.path.isdir(os.path.join(ROOT, prov["study"])), prov["study"]


STUDIES = [("robust_final", "robust_learned", "robust_tuned_pd", "tuned_pd"),  # (study, learned, PD, its rows)
           ("realistic_final", "realistic_learned", "realistic_tuned_pd", "hand")]  # (the PD retuned for it)


@pytest.mark.parametrize("study,learned_name,pd_name,pd_coupling", STUDIES)
def test_the_quoted_test_rows_are_the_studys(study, learned_name, pd_name, pd_coupling):
    final = os.path.join(ROOT, "results", study)
    rows = [r for r in store_lib.Store.read(final).rows() if r["kind"] == "eval" and r["iteration"] is None]
    shipped = json.load(open(os.path.join(final, "shipped.json")))
    learned = json.load(open(policyfile.shipped(learned_name)[:-4] + ".json"))
    pd = json.load(open(policyfile.shipped(pd_name)[:-4] + ".json"))
    assert learned["study"] == pd["study"] == os.path.relpath(final, ROOT)
    assert learned["seed"] == shipped["seed"] and learned["validation_scores"] == shipped["scores"]
    test_seed = {r["test_seed"] for r in rows}
    assert len(test_seed) == 1 and test_seed != {seeds.VALIDATION_SEED}
    assert (test_seed == {seeds.TEST_SEED}) == (study == "robust_final")  # the realistic study: a fresh seed
    for rec, coupling, seed in ((learned, "learned", shipped["seed"]), (pd, pd_coupling, None)):
        mine = sorted((r for r in rows if r["coupling"] == coupling and r["seed"] == seed
                       and r["value"] == shipped["value"]), key=lambda r: r["level"])
        assert mine, (coupling, seed)
        assert {rec["test"]["test_seed"]} == test_seed
        assert [(x["noise_scale"], x["n"], x["successes"]) for x in rec["test"]["rows"]] == [
            (r["level"], r["num"], r["successes"]) for r in mine]


@pytest.mark.parametrize("study", [s[0] for s in STUDIES])
def test_the_shipped_seed_is_the_median_on_validation_starts(study):
    shipped = json.load(open(os.path.join(ROOT, "results", study, "shipped.json")))
    assert shipped["validation"]["seed"] == seeds.VALIDATION_SEED != seeds.TEST_SEED
    means = sorted((float(np.mean(v)), int(s)) for s, v in shipped["scores"].items())
    assert len(means) == 10 and shipped["seed"] == means[(len(means) - 1) // 2][1]


def test_the_realistic_pd_carries_the_gains_its_search_chose():
    rec = json.load(open(os.path.join(ROOT, "results", "realistic_pd", "pd_search.json")))
    meta = policyfile.load_policy("realistic_tuned_pd")[2]
    assert meta["gains"] == rec["gains"] and meta["coupling"] == "hand"
    assert rec["task"] == {f"task.{k}": v for k, v in config_lib.REALISTIC.items()}


def test_the_tuned_pd_policy_carries_the_configs_tuned_gains():
    meta = policyfile.load_policy("robust_tuned_pd")[2]
    assert tuple(meta["gains"]["kp"]) == config_lib.TUNED_PD["hand_kp"]
    assert tuple(meta["gains"]["kd"]) == config_lib.TUNED_PD["hand_kd"]
    assert meta["gains"]["t_on"] == config_lib.TUNED_PD["hand_t_on"]


def test_an_unknown_shipped_name_lists_the_known_ones():
    with pytest.raises(policyfile.PolicyFileError, match="the package ships robust_learned"):
        policyfile.shipped("robust")


@pytest.mark.slow
def test_the_main_job_prints_and_writes_what_results_main_job_holds(tmp_path):
    """The README's main job, run as written (a fresh process, the default configuration), prints the line
    results/main_job/run.json quotes and writes its eval.json rows: a change to the compiled programs that moves the
    one-seed result (float32 rounding grows over phase (b)) fails here rather than leaving the quoted numbers
    stale."""
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, "-m", "mjx_ballcup", "learn", "--out", str(tmp_path / "default")],
                         capture_output=True, text=True, timeout=1500)
    assert res.returncode == 0, res.stderr[-3000:]
    record = json.load(open(os.path.join(root, "results", "main_job", "run.json")))
    got = json.loads((tmp_path / "default" / "eval.json").read_text())
    # XLA compiles for the host CPU: where its vector width differs from the recording machine's, float32 rounding
    # grows over phase (b) into another policy; such a CPU's line and rows are recorded beside (run.json "elsewhere")
    other = [e for e in record.get("elsewhere", []) if e["cpu"] == provenance.cpu_features()]
    if other:
        assert res.stdout.strip().splitlines()[-1] == other[0]["printed"]
        digest = hashlib.sha256(json.dumps(got["rows"], sort_keys=True).encode()).hexdigest()
        assert digest == other[0]["eval_rows_sha256"]
    else:
        assert res.stdout.strip().splitlines()[-1] == record["printed"]
        want = json.load(open(os.path.join(root, "results", "main_job", "eval.json")))
        assert got["rows"] == want["rows"]
    readme = open(os.path.join(root, "README.md")).read()
    assert record["printed"] in readme  # the README quotes the recording machine's line
