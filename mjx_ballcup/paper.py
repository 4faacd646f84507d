"""The paper's numbers (Kober, Mohler & Peters 2008, §IV-A), defined here once and imported wherever needed.

A light module (no jax, no MuJoCo) so that the configuration can use them before jax is set up.
"""

ALPHA = 10000.0  # reward sharpness alpha, 1/m^2: r_t = exp(-alpha ((x_c - x_b)^2 + (y_c - y_b)^2))
PAPER_POS_STD = 0.01  # std of the ball's initial x, y offset in the coupling's training, m
PAPER_VEL_STD = 0.1  # std of the ball's initial x, y velocity, m/s
TRIALS_PHASE_A = "60-80"  # trials to consistent nominal success after imitation
TRIALS_PHASE_B = "600-800"  # trials until the coupling's learning converges
