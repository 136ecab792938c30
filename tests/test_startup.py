"""The first run: one kernel cache for every entry point, compilation ahead of the first job
(``pipebed compile``), a visible compiling phase and an ETA without the compilation in it."""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from pipebed.engine import Progress, Scene, cache, run
from pipebed.engine.cache import source_stamp
from pipebed.engine.run import COMPILING, STEPPING
from pipebed.engine.simulation import Simulation
from pipebed.engine.warmup import WARMUP_SCENES
from pipebed.server.db.jobstore import JobStore
from pipebed.server.runner.worker import Monitor, WorkerTask

REPO = Path(__file__).resolve().parents[1]

SPAWNED = """
import json, multiprocessing, os, sys
import numba
from pipebed import engine
def child(queue):
    queue.put(os.environ.get("NUMBA_CACHE_DIR"))

if __name__ == "__main__":
    queue = multiprocessing.get_context("spawn").Queue()
    proc = multiprocessing.get_context("spawn").Process(target=child, args=(queue,))
    proc.start()
    print(json.dumps({"engine": str(engine.CACHE_DIR), "numba": numba.config.CACHE_DIR,
                      "spawned": queue.get(timeout=60)}))
    proc.join()
"""


def cache_dirs(tmp_path: Path, env: dict[str, str]) -> dict[str, str]:
    script = tmp_path / "spawned.py"
    script.write_text(SPAWNED)
    out = subprocess.run([sys.executable, str(script)], env=env, check=True,
                         capture_output=True, text=True, cwd=tmp_path)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_one_cache_folder_for_the_engine_numba_and_spawned_workers(tmp_path):
    """Without NUMBA_CACHE_DIR, importing the engine (even after Numba, as the server's worker
    does) sets the checkout's .cache/numba, and a spawned worker process inherits it; a given
    NUMBA_CACHE_DIR is kept."""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    stamp = f"src-{source_stamp()}"
    default = str(REPO / ".cache" / "numba" / stamp)
    assert cache_dirs(tmp_path, env) == {"engine": default, "numba": default, "spawned": default}
    given = str(tmp_path / "kernels" / stamp)
    for passed in (tmp_path / "kernels", given, tmp_path / "kernels" / "src-0123456789abcdef"):
        assert cache_dirs(tmp_path, {**env, "NUMBA_CACHE_DIR": str(passed)}) == {
            "engine": given, "numba": given, "spawned": given}


def test_kernel_cache_follows_every_kernel_source(tmp_path, monkeypatch):
    """The kernel folder changes with any engine file that defines kernels, not with the others:
    Numba checks only a kernel's own file, so the contact kernels kept the force law of an edited
    contacts/laws.py (the smooth lubrication switch-on was first measured with the old one).
    Older source versions beyond KEEP are removed."""
    copy = tmp_path / "engine"
    shutil.copytree(REPO / "engine", copy, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(cache, "ENGINE", copy)
    first = cache.source_stamp()
    (copy / "scene.py").write_text((copy / "scene.py").read_text() + "\n# no kernel here\n")
    assert cache.source_stamp() == first
    laws = copy / "contacts" / "laws.py"
    laws.write_text(laws.read_text().replace("SWITCH_POWER = 3.0", "SWITCH_POWER = 4.0"))
    second = cache.source_stamp()
    assert second != first
    base = tmp_path / "kernels"
    for k in range(cache.KEEP + 2):
        (base / f"src-old{k}").mkdir(parents=True)
        os.utime(base / f"src-old{k}", (k, k))
    folder = cache.kernel_folder(base)
    assert folder == base / f"src-{second}"
    kept = sorted(p.name for p in base.iterdir())
    assert kept == sorted([folder.name] + [f"src-old{k}" for k in (5, 4, 3)])


TINY = {
    "case1": ["numerics.cells_per_diameter=8", "domain.length=5e-3"],
    "case2": ["numerics.cells_per_diameter=8", "domain.length=5e-3"],
    "case3": ["numerics.cells_per_diameter=8", "domain.length=5e-3"],
    "first": [],
    "poiseuille": ["domain.length=5e-4"],
    "stokes_array": ["numerics.cells_per_diameter=8"],
    "bounce_st27": ["numerics.cells_per_diameter=6"],
}
"""Each repository scene on a coarse grid (the kernels' signatures do not depend on the size)."""

COVERAGE = """
import json, sys, tempfile
from pathlib import Path
import numba
from numba.core.dispatcher import Dispatcher
from pipebed import engine
from pipebed.engine import Cancelled, Scene, run
from pipebed.engine.warmup import compile_kernels

def signatures():
    out = {}
    for name, module in list(sys.modules.items()):
        if name.startswith("pipebed.engine."):
            for attr, obj in vars(module).items():
                if isinstance(obj, Dispatcher):
                    out[f"{name}.{attr}"] = {str(s) for s in obj.signatures}
    return out

compile_kernels()
before = signatures()
tiny = json.loads(sys.argv[1])
with tempfile.TemporaryDirectory() as scratch:
    for name, overrides in tiny.items():
        for initial, precision in [("random", "float64"), ("random", "float32"),
                                   *([("settled", "float64")] if name == "first" else [])]:
            scene = Scene.from_file(f"scenes/{name}.toml",
                                    [*overrides, "run.steps=3", f"run.initial='{initial}'",
                                     f"numerics.precision='{precision}'"])
            out = Path(scratch) / f"{name}_{initial}_{precision}.zarr"
            calls = []
            try:
                run(scene, out, should_stop=lambda: calls.append(1) or len(calls) > 2)
            except Cancelled:
                run(scene, out, resume=True)
after = signatures()
new = {k: sorted(v - before.get(k, set())) for k, v in after.items() if v - before.get(k, set())}
print(json.dumps({"compiled": sum(map(len, before.values())), "new": new}))
"""


def test_pipebed_compile_runs_the_precisions_in_parallel_processes():
    """``pipebed compile --jobs 2`` runs each warm-up scene once in each precision, the two
    precisions in two spawned processes, and reports every one of them."""
    command = [str(Path(sys.executable).with_name("pipebed")), "compile", "--jobs", "2"]
    out = subprocess.run(command, env={**os.environ, "NUMBA_NUM_THREADS": "1"}, check=True,
                         capture_output=True, text=True, cwd=REPO, timeout=840).stdout
    assert "float64 and float32, 2 at once" in out
    reported = [line.split()[0] for line in out.splitlines() if line.startswith("  ")]
    assert sorted(reported) == sorted([*WARMUP_SCENES, *(f"{n}/float32" for n in WARMUP_SCENES)])
    assert out.splitlines()[-1].startswith("done in ")


def test_compile_covers_every_kernel_of_the_scenes():
    """After ``pipebed compile``, running (and resuming) every scene of scenes/, in float64 and
    in float32 (the first-run scene also from a settled start), needs no kernel signature the
    warm-up did not compile."""
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", COVERAGE, json.dumps(TINY)], env=env,
                         check=True, capture_output=True, text=True, cwd=REPO, timeout=840)
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert seen["compiled"] > 50  # the check sees the kernels (it saw none under a wrong name)
    assert seen["new"] == {}


class SlowFirstStep(Simulation):
    """A simulation whose first step takes 2 s longer, as when it compiles the kernels."""

    def step(self) -> None:
        if self.step_count == 0:
            time.sleep(2.0)
        super().step()


def test_progress_reports_compiling_then_an_eta_without_the_first_step(tmp_path, monkeypatch):
    monkeypatch.setattr(importlib.import_module("pipebed.engine.run"), "Simulation", SlowFirstStep)
    scene = Scene.model_validate({**WARMUP_SCENES["pipe_without_particles"],
                                  "run": {"steps": 60, "output_interval": 1.0}})
    reports: list[Progress] = []
    run(scene, tmp_path / "slow.zarr", progress=reports.append)
    assert reports[0].phase == COMPILING and reports[0].step == 0 and reports[0].eta_s is None
    assert [r.phase for r in reports[1:]] == [STEPPING] * (len(reports) - 1)
    assert reports[1].step == 1 and reports[1].eta_s is None  # no rate from one step
    by_step = {r.step: r for r in reports}
    per_step = (by_step[50].wall_s - by_step[20].wall_s) / 30
    assert per_step < 0.02, "the steps are too slow for this test to tell the rates apart"
    eta = by_step[20].eta_s
    # counting the slow first step would give at least 40 * 2 s / 20 = 4 s
    assert eta == pytest.approx(40 * per_step, rel=2.0) and eta < 1.0
    assert reports[-1].eta_s == 0.0


def test_a_resumed_run_reports_compiling_at_its_checkpoint(tmp_path):
    scene = Scene.model_validate({**WARMUP_SCENES["pipe_without_particles"],
                                  "run": {"steps": 4, "output_interval": 1.0}})
    run(scene, tmp_path / "a.zarr")
    longer = Scene.model_validate({**WARMUP_SCENES["pipe_without_particles"],
                                   "run": {"steps": 8, "output_interval": 1.0}})
    reports: list[Progress] = []
    run(longer, tmp_path / "a.zarr", resume=True, progress=reports.append)
    assert (reports[0].phase, reports[0].step, reports[0].fraction) == (COMPILING, 4, 0.5)
    assert reports[-1].step == 8 and reports[-1].phase == STEPPING


def test_the_job_message_says_compiling_then_running(tmp_path):
    """The worker's progress callback carries the phase into the job's status message."""
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("x", "{}", 1, 10)
    job = store.claim_next()
    task = WorkerTask(job_id=job.id, attempt=job.attempt, db_path=str(store.path),
                      job_dir=str(tmp_path / "job"), threads=1)
    monitor = Monitor(task.channel(), task, threading.Event())
    common = dict(n_steps=10, t=0.0, t_star=0.0, wall_s=1.0, fraction=0.0)
    monitor.report(Progress(step=0, eta_s=None, phase=COMPILING, **common))
    monitor.beat()
    assert store.get(job.id).message.startswith("compiling")
    monitor.report(Progress(step=1, eta_s=3.0, phase=STEPPING, **common))
    monitor.beat()
    assert store.get(job.id).message == "running" and store.get(job.id).step == 1


def test_the_cli_bar_shows_the_compiling_phase_and_the_engines_eta(tmp_path):
    scene = tmp_path / "tiny.json"
    scene.write_text(Scene.model_validate({**WARMUP_SCENES["pipe_without_particles"],
                                           "run": {"steps": 30, "output_interval": 1.0}})
                     .to_json())
    out = subprocess.run([sys.executable, "-m", "pipebed.cli", "run", str(scene), "--out",
                          str(tmp_path / "tiny.zarr")], check=True, capture_output=True,
                         text=True, cwd=REPO)
    bar = out.stderr.replace("\r", "\n")
    assert "compiling:" in bar and "running:" in bar and "ETA" in bar
    assert "step/s" not in bar  # tqdm's own rate would count the compilation


def test_serve_takes_the_knobs_left_out_from_the_environment(monkeypatch, tmp_path):
    """The README's table: PIPEBED_* variables set what `pipebed serve` is not told."""
    import pipebed.server.app as app
    from pipebed.cli import main

    seen: dict = {}

    class FakeApp:
        """What serve() reads of the app: its viewers (for the banner); uvicorn gets it."""

        def __init__(self, settings) -> None:
            self.settings = settings
            self.state = SimpleNamespace(viewers=SimpleNamespace(available=False))

    monkeypatch.setattr(app, "create_app", FakeApp)
    monkeypatch.setattr(app.uvicorn, "run", lambda fake, **kw: seen.update(kw, s=fake.settings))
    for name, value in {"PORT": "8123", "DATA_DIR": str(tmp_path / "d"), "TOKEN": "secret",
                        "THREADS_PER_WORKER": "3", "WORKERS": "2"}.items():
        monkeypatch.setenv(f"PIPEBED_{name}", value)
    assert main(["serve"]) == 0
    settings = seen["s"]
    assert (seen["port"], settings.data_dir, settings.threads, settings.workers) == (
        8123, tmp_path / "d", 3, 2)
    assert settings.token.get_secret_value() == "secret"
    assert main(["serve", "--port", "9000", "--data-dir", str(tmp_path / "e")]) == 0
    assert (seen["port"], seen["s"].data_dir) == (9000, tmp_path / "e")


def test_version(capsys):
    from pipebed.cli import main
    from pipebed.engine import __version__

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out.strip() == f"pipebed {__version__}"
