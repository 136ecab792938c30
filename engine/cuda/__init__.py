"""The step on one NVIDIA GPU through Numba's CUDA target (issue 16, ``numerics.device = "cuda"``).

Fields stay on the device; the store receives frames copied back on its schedule. Without a GPU
every kernel here runs under Numba's CUDA simulator (``NUMBA_ENABLE_CUDASIM=1``), which is how the
tests check it against the CPU path.
"""
