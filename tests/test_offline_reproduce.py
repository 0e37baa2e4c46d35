"""The ``offboard reproduce`` command itself: options, outputs, errors."""

import json
import subprocess
import sys


def reproduce(*args):
    return subprocess.run([sys.executable, "-m", "offboard.cli", "reproduce", "--quiet", *args],
                          capture_output=True, text=True, timeout=600)


def test_single_case_writes_metrics_and_its_figure(tmp_path):
    r = reproduce("--case", "case1_static", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert list(metrics) == ["case1_static"]
    m = metrics["case1_static"]["laws"]["ndo_backstepping"]
    assert m["final_bearing_error"] < 1e-3
    fig = tmp_path / "fig4.png"
    assert fig.stat().st_size > 10_000 and fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "sweep.json").exists()  # the sweep runs only with --case all|sweep


def test_unknown_case_is_a_one_line_error(tmp_path):
    r = reproduce("--case", "case9", "--out", str(tmp_path))
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "case9" in r.stderr and "Traceback" not in r.stderr
