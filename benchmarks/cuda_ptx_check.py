"""Compile every CUDA kernel of the step for a real GPU (PTX for sm_90) without a GPU.

The simulator (the tests) runs the kernels as Python, so it does not type them as Numba's CUDA
target does. This script records, under the simulator, the argument types of every kernel
launch of a few steps (the pipe with two spheres, with and without collisions, a duct walled in
y and z, a closed box, a pipe two cells long), then, in a second process without the simulator,
compiles each kernel for those types with ``numba.cuda.compile_ptx`` (NVVM only: no driver, no
GPU).

    python benchmarks/cuda_ptx_check.py

needs numba-cuda, cuda-bindings and NVVM/NVRTC (the ``nvidia-cuda-nvcc-cu12`` and
``nvidia-cuda-nvrtc-cu12`` wheels; their libraries on LD_LIBRARY_PATH). Prints one line per kernel
and signature; exits non-zero if one fails.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def record(path: Path) -> None:
    """Under the simulator: a few steps, every kernel launch's argument types into ``path``."""
    import numpy as np
    from numba import typeof
    from numba.cuda.simulator import kernel as sim

    sys.path.insert(0, str(ROOT / "tests"))
    from test_cuda_fluid import CHANNEL, CLOSED, PIPE, scene, with_spheres

    from pipebed.engine.simulation import Simulation

    seen: set[tuple[str, str, tuple]] = set()
    launch = sim.FakeCUDAKernel.__call__

    def typed(arg: object) -> object:
        inner = getattr(arg, "_ary", arg)
        return typeof(np.ascontiguousarray(inner) if isinstance(inner, np.ndarray) else inner)

    def recording(self: sim.FakeCUDAKernel, *args: object) -> object:
        if not self._device:
            seen.add((self.fn.__module__, self.fn.__qualname__, tuple(typed(a) for a in args)))
        return launch(self, *args)

    sim.FakeCUDAKernel.__call__ = recording
    short = {**PIPE, "domain": {**PIPE["domain"], "length": 7.5e-4}}
    for data in (with_spheres(PIPE, collisions=True), with_spheres(PIPE, collisions=False),
                 CHANNEL, CLOSED, short):
        Simulation(scene(data, "cuda")).run_steps(1)
    path.write_bytes(pickle.dumps(sorted(seen, key=str)))


def compile_all(path: Path) -> int:
    """Without the simulator: compile each recorded kernel for its types (sm_90)."""
    import importlib
    import types

    import numba.cuda.dispatcher as dispatcher
    from numba import cuda

    # a device function asks the current device for its compute capability: there is none
    dispatcher.get_current_device = lambda: types.SimpleNamespace(compute_capability=(9, 0))
    failed = 0
    for module, name, sig in pickle.loads(path.read_bytes()):
        kernel = getattr(importlib.import_module(module), name)
        try:
            ptx, _ = cuda.compile_ptx(kernel.py_func, sig, cc=(9, 0))
            print(f"ok     {module}.{name}{sig}: {len(ptx)} bytes of PTX")
        except Exception as exc:
            failed += 1
            print(f"FAILED {module}.{name}{sig}: {type(exc).__name__}: {exc}")
    print(f"{failed} of {len(pickle.loads(path.read_bytes()))} failed")
    return 1 if failed else 0


def main() -> int:
    if len(sys.argv) == 3:
        what, path = sys.argv[1], Path(sys.argv[2])
        return record(path) or 0 if what == "record" else compile_all(path)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    with tempfile.TemporaryDirectory() as tmp:
        sigs = Path(tmp) / "signatures.pickle"
        subprocess.run([sys.executable, __file__, "record", str(sigs)], check=True,
                       env={**env, "NUMBA_ENABLE_CUDASIM": "1"})
        return subprocess.run([sys.executable, __file__, "compile", str(sigs)],
                              env={**env, "NUMBA_ENABLE_CUDASIM": "0"}).returncode


if __name__ == "__main__":
    sys.exit(main())
