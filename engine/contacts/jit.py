"""How the contact kernels are compiled: each loop body once, as a parallel kernel and as its
serial twin for small systems (``parallel_and_serial``)."""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any

from numba import njit

PARALLEL_KERNEL = {"parallel": True, "cache": True}
"""Options of the parallel kernels (a ``prange`` outer loop)."""

SERIAL_KERNEL = {"cache": True, "_nrt": False, "nogil": True}
"""Options of the serial twins of the parallel kernels (``*_serial``, for small systems) and of
the sub-step loop that calls them: no reference counting (Numba's ``_nrt`` option; the helpers
they call inherit it). They allocate nothing, and the reference counting of the arrays handed to
a helper once per particle made a serial loop 1.5-2x slower than the same loop under ``prange``
(measured with benchmarks/bench_contacts.py, docs/performance_contacts.md). They release the GIL
(``nogil``): the sub-step loop runs all of a stage's sub-steps in one call, and the job worker's
heartbeat thread must run meanwhile, or a cancelled job would not stop until the stage ends (a
parallel region releases the GIL by itself; the serial loop held it, and
``tests/test_server_faults.py::test_cancel_within_a_second_during_a_long_step`` failed)."""


def parallel_and_serial(body: Callable[..., Any]) -> tuple[Any, Any]:
    """The kernel ``body`` (an outer ``prange`` loop) compiled twice: with ``PARALLEL_KERNEL``,
    and with ``SERIAL_KERNEL``, where ``prange`` is ``range`` (one thread, Numba's thread count
    left alone). Returns (kernel, kernel_serial).

    The serial twin compiles a copy of the function named ``<name>_serial``: Numba's on-disk
    cache files a function under its module and qualified name, keyed by signature and bytecode
    but not by the compile options, so two dispatchers of one function would overwrite each
    other's cached machine code, and the next process would load the serial code for both (or
    the parallel code for both)."""
    twin = types.FunctionType(body.__code__, body.__globals__, f"{body.__name__}_serial",
                              body.__defaults__, body.__closure__)  # fmt: skip
    twin.__qualname__ = f"{body.__qualname__}_serial"
    twin.__module__ = body.__module__
    twin.__doc__ = f"``{body.__name__}`` on one thread, for small systems."
    twin.__annotations__ = dict(body.__annotations__)
    return njit(**PARALLEL_KERNEL)(body), njit(**SERIAL_KERNEL)(twin)
