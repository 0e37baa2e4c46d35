"""A corpus of broken drone configs and formation files (tests/data/bad_configs/): `offboard check FILE`
and, for drone configs, `offboard run FILE` each print exactly one line ``error: file:line: field: what``
on stderr and exit 2, never a traceback; `offboard run` fails before it creates any socket.

Each corpus file states what it breaks and the line and field the error must name, in two comments
(``# breaks: ...``, ``# expect: line N: FIELD``); files that cannot carry a comment (empty, binary)
have them in ``FILE.expect`` beside them.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "tests" / "data" / "bad_configs"
FILES = sorted(CORPUS.glob("*.yaml"))
DRONE_CONFIGS = [p for p in FILES if p.name.startswith("drone_")]

# `offboard run` under an audit hook: creating, binding or connecting any socket exits 99
NO_SOCKETS = """\
import os, sys
def hook(event, args):
    if event in ("socket.__new__", "socket.bind", "socket.connect", "socket.sendto"):
        sys.stderr.write("socket opened: " + event + "\\n"); sys.stderr.flush(); os._exit(99)
sys.addaudithook(hook)
from offboard.cli import main
sys.exit(main(sys.argv[1:]))
"""


def expectation(path: Path) -> tuple[int, str]:
    """(line, field) from the file's ``# expect:`` comment or its ``.expect`` companion."""
    side = path.with_name(path.name + ".expect")
    text = side.read_text() if side.exists() else path.read_text()
    breaks = re.search(r"^# breaks: \S", text, re.M)
    assert breaks, f"{path.name}: no '# breaks:' comment saying what it breaks"
    m = re.search(r"^# expect: line (\d+): (\S+)$", text, re.M)
    assert m, f"{path.name}: no '# expect: line N: FIELD' comment"
    return int(m.group(1)), m.group(2)


def check_one_line(out: subprocess.CompletedProcess, path: Path) -> None:
    line, field = expectation(path)
    assert out.returncode == 2, (out.returncode, out.stderr)
    assert "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.splitlines()
    assert len(lines) == 1, out.stderr
    rel = path.relative_to(ROOT)
    m = re.match(rf"^error: {re.escape(str(rel))}:(\d+): (\S+?)(?:: | \()", lines[0])
    assert m, lines[0]
    assert (int(m.group(1)), m.group(2)) == (line, field), lines[0]


def test_corpus_is_large_enough():
    assert len(FILES) >= 30
    assert len(DRONE_CONFIGS) >= 15 and len(FILES) - len(DRONE_CONFIGS) >= 10


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_offboard_check_names_file_line_field(path):
    out = subprocess.run([sys.executable, "-m", "offboard.cli", "check", str(path.relative_to(ROOT))],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    check_one_line(out, path)
    assert out.stdout == ""


@pytest.mark.parametrize("path", DRONE_CONFIGS, ids=[p.name for p in DRONE_CONFIGS])
def test_offboard_run_fails_before_any_socket(path):
    out = subprocess.run([sys.executable, "-c", NO_SOCKETS, "run", str(path.relative_to(ROOT))],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert "socket opened" not in out.stderr, out.stderr
    check_one_line(out, path)


def test_the_audit_hook_sees_sockets(tmp_path):
    """The no-socket check can fail: a valid config gets as far as opening its link."""
    good = ROOT / "configs" / "drones" / "sim-cube" / "drone3.yaml"
    out = subprocess.run([sys.executable, "-c", NO_SOCKETS, "run", str(good), "--port-offset", "23000",
                          "--duration", "0.1", "--log", str(tmp_path / "log.csv")],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 99 and "socket opened" in out.stderr, (out.returncode, out.stderr)
