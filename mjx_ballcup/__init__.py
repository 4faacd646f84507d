"""mjx_ballcup: perceptually coupled motor primitives learned with PoWER on Ball-in-a-Cup in MuJoCo MJX.

Kober, Mohler & Peters (2008), "Learning perceptual coupling for motor primitives".
Importing the package appends the XLA CPU flags MJX needs (see :mod:`mjx_ballcup._xla`) before jax loads.
"""

from mjx_ballcup import _xla

_xla.configure()

__version__ = "0.1.0"
