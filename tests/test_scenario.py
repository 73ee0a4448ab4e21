"""End-to-end: the PMSM tracking scenario on a short profile writes a consistent report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.closedloop.report import (
    MAIN_COLUMNS,
    ORACLE,
    STEADY_KEYS,
    format_value,
    render_report,
)
from icndm_mpc.closedloop.sim import ClosedLoopResult

SCRIPT = ROOT / "scenarios" / "pmsm_tracking.py"
MODELS_SHIPPED = (RESOURCES / "models" / "pmsm_icndm" / "card.json").exists() and (
    RESOURCES / "models" / "pmsm_node" / "card.json"
).exists()


def _run(out: Path, controllers: str, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(SCRIPT), "--controllers", controllers, "--duration", "0.03",
           "--out", str(out), "--quiet", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


def _table_rows(report: str) -> dict[str, list[str]]:
    lines = report.split("## Per controller", 1)[1].strip().splitlines()
    rows = {}
    for line in lines[2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pmsm_tracking")
    names = "pi,nominal-nmpc,oracle-nmpc,icndm-rti" if MODELS_SHIPPED else "pi,nominal-nmpc"
    proc = _run(out, names)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


@pytest.mark.slow
def test_report_files_and_table_come_from_metrics(report_dir: Path) -> None:
    for name in ("report.md", "metrics.json", "config.json", "currents_all.png",
                 "compute_time.png"):
        assert (report_dir / name).stat().st_size > 0, name
    metrics = json.loads((report_dir / "metrics.json").read_text())
    ctrl = metrics["controllers"]
    assert "pi" in ctrl and "nominal-nmpc" in ctrl and "nominal-nmpc-noest" in ctrl
    for m in ctrl.values():
        for key in ("rmse_id", "rmse_iq", "voltage_violations", "current_violations",
                    "step_time_median_s", "step_time_p99_s", "fallbacks"):
            assert key in m
        assert m["voltage_violations"] == 0
        assert m["n_steps"] == 300
    text = (report_dir / "report.md").read_text()
    rows = _table_rows(text)
    assert set(rows) == set(ctrl)
    # every table's header has as many cells as its rows (a "|" in a label would split one)
    for table in text.split("\n\n"):
        lines = [ln for ln in table.strip().splitlines() if ln.startswith("|")]
        if len(lines) >= 3:
            widths = {ln.strip().strip("|").count("|") for ln in lines}
            assert len(widths) == 1, lines[0]
    for name, cells in rows.items():
        want = [format_value(ctrl[name].get(key), scale, fmt) for _, key, scale, fmt in
                MAIN_COLUMNS]
        assert cells == want, name


@pytest.mark.slow
def test_excess_and_steady_state_columns_come_from_metrics(report_dir: Path) -> None:
    metrics = json.loads((report_dir / "metrics.json").read_text())
    ctrl = metrics["controllers"]
    segs = metrics["config"]["segments"]
    assert ORACLE in ctrl and f"{ORACLE}-noest" in ctrl
    rows = _table_rows((report_dir / "report.md").read_text())
    header = [c[0] for c in MAIN_COLUMNS]
    for name, m in ctrl.items():
        oracle = ctrl[f"{ORACLE}-noest" if name.endswith("-noest") else ORACLE]
        assert m["rmse_excess_over_oracle_a"] == pytest.approx(m["rmse_i"] - oracle["rmse_i"],
                                                               abs=1e-12)
        for key in STEADY_KEYS:  # worst over the segments whose references are reachable
            want = max(m["segments"][s["name"]][key] for s in segs if s["reachable"])
            assert m[key] == want, (name, key)
        for col, key, fmt in (("excess over oracle [A]", "rmse_excess_over_oracle_a", ".3f"),
                              ("steady p-p [A]", "ss_p2p_a", ".1f"),
                              ("steady offset [A]", "ss_offset_a", ".1f")):
            assert rows[name][header.index(col)] == format_value(m[key], 1.0, fmt)
    assert ctrl[ORACLE]["rmse_excess_over_oracle_a"] == 0.0
    # The low-speed steady state, recomputed from the saved arrays: second half of each hold.
    res = ClosedLoopResult.load(report_dir / "results" / "pi")
    low = segs[0]
    k0, k1 = (int(round(low[t] / res.settings.ts)) for t in ("t0", "t1"))
    p2p = []
    for idx in np.array_split(np.arange(k0, k1), len(low["references_A"])):
        tail = idx[len(idx) - len(idx) // 2:]
        p2p.append(np.ptp(res.i_true[tail] - res.i_ref[tail], axis=0).max())
    assert ctrl["pi"]["segments"][low["name"]]["ss_p2p_a"] == pytest.approx(max(p2p))


@pytest.mark.slow
def test_report_renders_again_identically(report_dir: Path) -> None:
    before = json.loads((report_dir / "metrics.json").read_text())
    text = (report_dir / "report.md").read_text()
    (report_dir / "report.md").unlink()  # rendered again from the saved results alone
    render_report(report_dir)
    after = json.loads((report_dir / "metrics.json").read_text())
    assert before == after
    assert (report_dir / "report.md").read_text() == text


def test_unknown_controller_is_rejected(tmp_path: Path) -> None:
    proc = _run(tmp_path, "pi,warp-drive")
    assert proc.returncode == 2
    assert "warp-drive" in proc.stderr


def test_too_short_duration_is_rejected(tmp_path: Path) -> None:
    cmd = [sys.executable, str(SCRIPT), "--controllers", "pi", "--duration", "0.001", "--out",
           str(tmp_path), "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "duration" in proc.stderr
