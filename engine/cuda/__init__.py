"""The step on one NVIDIA GPU through Numba's CUDA target (issue 16, ``numerics.device = "cuda"``).

Fields stay on the device; the store receives frames copied back on its schedule. Without a GPU
every kernel here runs under Numba's CUDA simulator (``NUMBA_ENABLE_CUDASIM=1``), which is how the
tests check it against the CPU path.
"""

import sys

from numba import config

SIMULATOR_SWITCH_S = 1e-4
"""The interpreter's thread switch interval under the simulator (Python's default is 5 ms).
The simulator runs each CUDA thread of a block as a Python thread, and its block manager polls
them in a loop that holds the GIL; whenever a simulated thread lets the GIL go (a contended
lock of an atomic, a NumPy call), the poll keeps it for a whole interval. At 5 ms a launch ran
10-100 times slower than its work, by chance from run to run: spreading 300 markers took 75 s
against 3.5 s at 0.1 ms, three RK stages of the particle model (tests/test_cuda_particles.py)
36-76 s against 9.5-11 s."""

if config.ENABLE_CUDASIM:
    sys.setswitchinterval(SIMULATOR_SWITCH_S)
