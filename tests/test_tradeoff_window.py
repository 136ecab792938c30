"""The case-3 window of benchmarks/tradeoff.py runs in pieces: paused at its wall-time budget
and continued from its checkpoint, it gives the numbers of the run in one piece, bit for bit
(the `paper` preset's window to t* = 50 takes longer than one sitting)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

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
