"""The wheel's smoke test (.ci/run): the evaluation it ran, from outside the checkout, used the installed package's
shipped policy and caught every start at 1x with the learned and the tuned PD coupling."""

import json
import os
import sys

import mjx_ballcup

path = sys.argv[1]
ev = json.load(open(path))
here = os.path.dirname(os.path.abspath(mjx_ballcup.__file__))
policy = os.path.normpath(os.path.join(os.path.dirname(path), ev["policy"]))
assert "site-packages" in here and policy.startswith(here), (here, policy)  # not the checkout's files
rows = {(r["coupling"], r["noise_scale"]): (r["successes"], r["n"]) for r in ev["rows"]}
assert rows == {("tuned_pd", 1.0): (8, 8), ("learned", 1.0): (8, 8)}, rows
print(f"wheel smoke test: {mjx_ballcup.__version__} from {here}: {rows}")
