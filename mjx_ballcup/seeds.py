"""The held-out starts, by seed (one home; imports nothing, so scripts read it before jax loads).

Development (choosing a recipe, a hyper-parameter, a variant) compares on VALIDATION_SEED's starts; final tables and
the default evaluation of ``mjx-ballcup learn`` / ``evaluate`` / ``sweep`` and ``mb.evaluate`` use TEST_SEED's, a seed
no study chose anything on. The robustness and comparison studies keep the fresh test seeds they reported on (their
scripts name them).
"""

VALIDATION_SEED = 1_000_003
TEST_SEED = 20_261_219


def role(seed: int) -> str:
    """What the starts of ``seed`` are for: ``"validation"`` (choices are made on them) or ``"test"`` (reported)."""
    return "validation" if int(seed) == VALIDATION_SEED else "test"
