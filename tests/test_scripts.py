"""The experiment and benchmark scripts answer --help, and the cheap ones run end to end at tiny sizes."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["experiments/make_demonstration.py", "experiments/reproduce.py", "benchmarks/rollouts_per_second.py",
           "benchmarks/make_table.py"]


@pytest.mark.parametrize("script", SCRIPTS)
def test_help(script):
    out = subprocess.run([sys.executable, os.path.join(ROOT, script), "--help"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "usage" in out.stdout.lower()


@pytest.mark.parametrize("script, args", [
    ("experiments/reproduce.py", ["--out", "x", "--seeds-a", "0"]),
    ("benchmarks/rollouts_per_second.py", ["--out", "x", "--batch-sizes", "0"]),
    ("experiments/make_demonstration.py", ["--iterations", "0"]),
])
def test_bad_arguments(script, args):
    out = subprocess.run([sys.executable, os.path.join(ROOT, script)] + args, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and "error" in out.stderr


def test_make_demonstration_tiny(tmp_path):
    path = tmp_path / "demo.npz"
    out = subprocess.run([sys.executable, os.path.join(ROOT, "experiments/make_demonstration.py"), "--out", str(path),
                          "--iterations", "2", "--population", "16", "--elite", "4", "--select", "best"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    from mjx_ballcup import demonstration as demo_lib

    demo = demo_lib.load(str(path))
    assert len(demo.time) == 240 and demo.meta["search"]["population"] == 16
    assert (tmp_path / "demo.md").exists() and (tmp_path / "demo.png").exists()
    assert json.loads(json.dumps(demo.meta))["rate_hz"] == 120.0
