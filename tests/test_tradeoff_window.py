"""The case-3 window of benchmarks/tradeoff.py runs in pieces: paused at its wall-time budget
and continued from its checkpoint, it gives the numbers of the run in one piece, bit for bit
(the `paper` preset's window to t* = 50 takes longer than one sitting)."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import tradeoff  # noqa: E402

WINDOW = 0.08  # t*: 13 steps of the draft preset, the last 7 sampled every fifth step
DRAFT = ['numerics.fidelity="draft"']


def test_a_paused_window_continues_to_the_same_numbers(tmp_path: Path):
    whole = tradeoff.case3(DRAFT, WINDOW)
    checkpoint = tmp_path / "case3.partial.npz"
    pieces = 0
    while True:
        try:
            split = tradeoff.case3(DRAFT, WINDOW, checkpoint, pause_after_s=0.0)
            break
        except tradeoff.Paused as paused:
            assert checkpoint.exists() and str(checkpoint) in str(paused)
            pieces += 1
    assert pieces == whole["steps"]  # each piece paused after its one step
    assert whole["samples"] >= 1 and not checkpoint.exists()
    assert whole["dpdx"] < 0.0  # the pressure drives the flow along +x against the bed
    split.pop("wall_before_s"), whole.pop("wall_before_s")
    assert split == whole


def test_a_window_in_one_piece_leaves_no_checkpoint(tmp_path: Path):
    checkpoint = tmp_path / "case3.partial.npz"
    out = tradeoff.case3(DRAFT, WINDOW, checkpoint, pause_after_s=None)
    assert not checkpoint.exists() and out["steps"] > 0
    with pytest.raises(tradeoff.Paused, match="paused at step 1,"):
        tradeoff.case3(DRAFT, WINDOW, checkpoint, pause_after_s=0.0)


def test_the_report_shows_the_bed_height_in_mm():
    """The window's bed height is measured in m (before: the report printed those metres,
    0.003, under the label 'bed height mm')."""
    standard = {"u_large": 0.1091, "u_small": 0.0453, "bed_height": 0.0030385, "dpdx": -1490.1,
                "steps": 15138, "cells": 1244160, "samples": 1543, "d_large": 0.001,
                "wall_s": 7556.0, "peak_rss_mib": 489.0, "run_rss_mib": 170.0}
    text = tradeoff.report({"preset/standard/case3": standard}, "tradeoff.py", 50.0)
    assert "| case3 | bed height mm | n/a | 3.04 | n/a |" in text
    assert "| case3 | dp/dx Pa/m | n/a | -1490.10 | n/a |" in text


def test_a_cache_of_windows_writes_their_table_against_paper_and_keeps_the_others(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """The long window runs on its own cache: its table gives each preset's difference from
    `paper`, and the page's precision and reference-problem tables stay as they are (before,
    such a cache replaced the precision table with its one estimate row)."""
    window = {"steps": 100, "cells": 1000, "samples": 10, "d_large": 0.001, "wall_s": 50.0,
              "z_large": 0.002, "z_small": 0.0015}
    paper = {**window, "u_large": 0.1, "u_small": 0.05, "bed_height": 0.003, "dpdx": -1500.0}
    draft = {**window, "u_large": 0.09, "u_small": 0.051, "bed_height": 0.0028, "dpdx": -1530.0}
    cache = tmp_path / "cache"
    cache.mkdir()
    for name, r in (("paper", paper), ("draft", draft)):
        (cache / f"preset__{name}__case3.json").write_text(json.dumps(r))
    md = tmp_path / "tradeoff.md"
    md.write_text("<!-- table:report -->\nreference problems\n<!-- /table:report -->\n"
                  "<!-- table:precision -->\nfloat32\n<!-- /table:precision -->\n")
    monkeypatch.setattr(sys, "argv", ["tradeoff.py", "--only", "none", "--window", "50",
                                      "--cache", str(cache), "--md", str(md),
                                      "--png", str(tmp_path / "p.png")])
    tradeoff.main()
    text = md.read_text()
    assert "reference problems\n" in text and "float32\n" in text
    assert ("| draft | 1,000 | 100 | 1.00e+05 | 0.0900 (-10.0 %) | 0.0510 (+2.0 %) "
            "| 2.80 (-0.20 d) | -1530.0 (+2.0 %) | 50 |") in text
    assert "| standard | not run |" in text
    assert "| paper | 1,000 | 100 | 1.00e+05 | 0.1000 | 0.0500 | 3.00 | -1500.0 | 50 |" in text
    assert not (tmp_path / "p.png").exists()


def allocate(mib: int) -> dict[str, float]:
    """A measurement that touches ``mib`` MiB of its own."""
    block = np.ones(mib * 2**20 // 8)
    return {"total": float(block.sum())}


def test_a_measurements_peak_memory_is_its_own(tmp_path: Path):
    """The peak memory of a measurement counts its spawned process alone. Before, it was Linux's
    ``ru_maxrss``, which a spawned child inherits from its parent's peak: with the parent holding
    the compiled kernels (1.1 GiB) every window showed 1.1 GiB and 'measured memory of the run'
    0 MiB."""
    held = np.ones(1024 * 2**20 // 8)  # the parent holds 1 GiB
    lines = list(tradeoff.run_all([("probe/allocate", allocate, (96,), tmp_path)], jobs=1))
    out = json.loads((tmp_path / "probe__allocate.json").read_text())
    assert lines and out["total"] == 96 * 2**17
    assert 90.0 <= out["run_rss_mib"] < 400.0  # its own 96 MiB, and not the parent's GiB
    assert out["peak_rss_mib"] < held.nbytes / 2**20


def started(marker: Path, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a measurement's process, once it has written its pid to ``marker``."""
    marker.write_text(str(os.getpid()))
    return fn(*args)


def stop_when_started(marker: Path, *pids_of: Callable[[int], list[int]], signum: int) -> None:
    """In a thread: once ``marker`` names the measurement's pid, send ``signum`` to the pids
    that each of ``pids_of`` gives for it."""
    def wait_and_send() -> None:
        deadline = time.monotonic() + 120.0
        while not marker.exists() or not marker.read_text():
            if time.monotonic() > deadline:
                return
            time.sleep(0.05)
        child = int(marker.read_text())
        for pid in [p for of in pids_of for p in of(child)]:  # in order: the command first
            os.kill(pid, signum)

    threading.Thread(target=wait_and_send, daemon=True).start()


def test_sigterm_to_the_command_pauses_its_running_window_and_starts_nothing_more(
        tmp_path: Path):
    """SIGTERM to the command alone, as ``pkill -f tradeoff.py`` sends it (before: the parent
    ended and its spawned window ran on, keeping the cores busy): the running window saves its
    checkpoint at the end of its step and pauses, the measurement queued behind it does not
    start, and the command raises ``Stopped``; the window continues from that checkpoint."""
    checkpoint, marker = tmp_path / "case3.partial.npz", tmp_path / "pid"
    items = [("probe/window", started, (marker, tradeoff.case3, DRAFT, 5.0, checkpoint),
              tmp_path),
             ("probe/allocate", allocate, (8,), tmp_path)]
    handlers = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    stop_when_started(marker, lambda child: [os.getpid()], signum=signal.SIGTERM)
    lines = []
    with pytest.raises(tradeoff.Stopped, match="continues the paused windows"):
        for line in tradeoff.run_all(items, jobs=1):
            lines.append(line)
    assert len(lines) in (1, 2) and lines[0].startswith("probe/window: paused at step ")
    assert lines[1:] in ([], ["probe/allocate: not started (stopped)"])
    assert checkpoint.exists() and not (tmp_path / "probe__allocate.json").exists()
    with np.load(checkpoint) as saved:
        assert 1 <= int(saved["sim.step"][0]) < 300  # the window's 5 t* are about 800 steps
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == handlers


def sleep(seconds: float) -> dict[str, float]:
    time.sleep(seconds)
    return {"slept": seconds}


def test_ctrl_c_drops_a_measurement_without_a_checkpoint_and_stops(tmp_path: Path):
    """Ctrl-C (SIGINT to the command and to its measurement): a measurement without a
    checkpoint is dropped, nothing is written, and the command raises ``Stopped``."""
    marker = tmp_path / "pid"
    items = [("probe/sleep", started, (marker, sleep, 120.0), tmp_path)]
    stop_when_started(marker, lambda child: [os.getpid()], lambda child: [child],
                      signum=signal.SIGINT)
    lines, t0 = [], time.monotonic()
    with pytest.raises(tradeoff.Stopped):
        for line in tradeoff.run_all(items, jobs=1):
            lines.append(line)
    assert lines == ["probe/sleep: stopped, not saved"] and time.monotonic() - t0 < 60.0
    assert not (tmp_path / "probe__sleep.json").exists()
