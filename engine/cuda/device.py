"""The device: Numba's CUDA target (or its simulator), the array module and the transforms.

On a GPU the fields and every kernel argument are Numba device arrays (a launch with them is
cheaper than with foreign ``__cuda_array_interface__`` objects, which Numba converts argument by
argument at each launch); ``as_xp`` views one as a CuPy array, without a copy, for the y-z
transforms of the projection (``cupyx.scipy.fft``, cuFFT) and the reductions (``max``, ``sum``).
Under Numba's CUDA simulator (``NUMBA_ENABLE_CUDASIM=1``, no GPU) the "device" arrays are NumPy
arrays and ``scipy.fft`` stands in for the transforms: the same kinds (DCT-II, r2c) as
engine/pressure.py, so the two paths agree to round-off.

Every kernel of engine/cuda is a grid-stride loop over its index range, so any launch covers it:
on a GPU ``launch(n)`` gives enough blocks of ``THREADS`` threads for one index each; under the
simulator, whose cost is a Python thread per CUDA thread, a few threads stride over all.
"""

from __future__ import annotations

import importlib.util
from types import ModuleType
from typing import Any

import numpy as np
from numba import config, cuda

THREADS = 256
"""Threads per block on a GPU."""
MAX_BLOCKS = 65_535
SIMULATOR_THREADS = 8
"""Threads of the one block a simulated launch runs (each a Python thread)."""


def simulator() -> bool:
    """True under Numba's CUDA simulator (NUMBA_ENABLE_CUDASIM=1, read when numba is imported):
    then NumPy arrays and scipy.fft stand in for the device arrays and cuFFT."""
    return bool(config.ENABLE_CUDASIM)


def installed(package: str) -> bool:
    return importlib.util.find_spec(package) is not None


def gpu_present() -> bool:
    """Whether Numba's CUDA target sees a GPU (raises where the driver or toolkit is broken)."""
    return bool(cuda.is_available())


def unavailable_reason() -> str | None:
    """Why ``numerics.device = "cuda"`` cannot run in this process (None: it can)."""
    if simulator():
        return None
    if not installed("numba_cuda"):
        return ("numba-cuda (Numba's CUDA target) is not installed; pip install "
                "'pipebed[cuda]'")
    try:
        present = gpu_present()
    except Exception as exc:  # a broken driver or toolkit is reported, not raised
        return f"Numba's CUDA target cannot start ({type(exc).__name__}: {exc})"
    if not present:
        return "no CUDA GPU is visible to Numba (numba.cuda.is_available() is false)"
    if not installed("cupy"):
        return ("CuPy (the cuFFT transforms of the projection) is not installed; pip install "
                "'pipebed[cuda]'")
    return None


def xp() -> ModuleType:
    """The array module of the device: CuPy on a GPU, NumPy under the simulator."""
    if simulator():
        return np
    import cupy

    return cupy


def fft() -> ModuleType:
    """The scipy.fft-compatible transforms: cupyx.scipy.fft on a GPU, scipy.fft otherwise."""
    if simulator():
        import scipy.fft

        return scipy.fft
    import cupyx.scipy.fft

    return cupyx.scipy.fft


def as_xp(a: Any) -> Any:
    """The device array ``a`` as an array of ``xp()`` (a CuPy view on a GPU, no copy)."""
    return a if simulator() else xp().asarray(a)


def to_device(a: np.ndarray) -> Any:
    """A device copy of the host array ``a`` (a Numba device array on a GPU)."""
    if simulator():
        return np.array(a, copy=True)
    return cuda.to_device(np.ascontiguousarray(a))


def to_host(a: Any, out: np.ndarray | None = None) -> np.ndarray:
    """A host copy of the device array ``a`` (Numba's or CuPy's; into ``out`` when given)."""
    if isinstance(a, np.ndarray):
        host = np.array(a, copy=True)
    elif hasattr(a, "copy_to_host"):
        if out is not None and out.flags.c_contiguous and out.shape == a.shape:
            return a.copy_to_host(out)
        host = a.copy_to_host()
    else:
        host = xp().asnumpy(a)
    if out is None:
        return host
    out[...] = host
    return out


def upload(dst: Any, src: np.ndarray) -> None:
    """Copy the host array ``src`` into the device array ``dst`` (same shape)."""
    if isinstance(dst, np.ndarray):
        dst[...] = src
    else:
        dst.copy_to_device(np.ascontiguousarray(src, dtype=dst.dtype))


def copy(dst: Any, src: Any) -> None:
    """dst[...] = src between two arrays on the same side (host or device)."""
    if isinstance(dst, np.ndarray):
        np.copyto(dst, src)
    else:
        dst.copy_to_device(src)


def empty_like(a: Any) -> Any:
    if isinstance(a, np.ndarray):
        return np.empty_like(a)
    return cuda.device_array_like(a)


def zeros(shape: tuple[int, ...], dtype: Any = np.float64) -> Any:
    return to_device(np.zeros(shape, dtype=dtype))


def launch(n: int) -> tuple[int, int]:
    """(blocks, threads) of a grid-stride kernel over n indices (a few threads when the kernels
    are simulated)."""
    if config.ENABLE_CUDASIM:
        return 1, SIMULATOR_THREADS
    return max(1, min(MAX_BLOCKS, -(-n // THREADS))), THREADS


def synchronize() -> None:
    """Wait for the kernels launched so far (the timers of a step read the clock after it)."""
    if not simulator():
        cuda.synchronize()


class Fields:
    """The padded fields of the step on the device: u, v, w, p, the predictor's output u* and
    its stored right-hand sides rhs^{k-2} (engine/simulation.py keeps the same on the host)."""

    def __init__(self, shape: tuple[int, int, int]) -> None:
        self.u, self.v, self.w, self.p = (zeros(shape) for _ in range(4))
        self.star = [zeros(shape) for _ in range(3)]
        self.rhs = [zeros(shape) for _ in range(3)]

    def arrays(self) -> dict[str, Any]:
        return {"u": self.u, "v": self.v, "w": self.w, "p": self.p}
