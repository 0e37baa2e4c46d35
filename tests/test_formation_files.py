"""Bad formation files: each kind gives its own one-line message naming file, line and field."""

import subprocess
import sys
import textwrap

import pytest

from offboard.formation import FormationError
from offboard.formation_file import load_formation

GOOD = """\
name: tri
frame: ned
agents: [1, 2, 3]
leaders: [1, 2]
edges:
  - [1, 2, [1, 0]]
  - [1, 3, [0, 1]]
  - [2, 3, [-0.7071067811865476, 0.7071067811865476]]
"""

BAD = {
    "non_unit": (GOOD.replace("[1, 3, [0, 1]]", "[1, 3, [0, 2]]"), r":7: edges\[1\] \(1, 3\): bearing \[0.0, 2.0\] is not a unit vector"),
    "zero": (GOOD.replace("[1, 3, [0, 1]]", "[1, 3, [0, 0]]"), r":7: edges\[1\] \(1, 3\): bearing is the zero vector"),
    "contradicting": (GOOD + "  - [3, 1, [0, 1]]\n", r":9: edges\[3\] \(3, 1\): contradicts edge \(1, 3\)"),
    "unknown_agent": (GOOD.replace("[1, 3, [0, 1]]", "[1, 4, [0, 1]]"), r":7: edges\[1\] \(1, 4\): unknown agent 4"),
    "one_leader": (GOOD.replace("leaders: [1, 2]", "leaders: [1]"), r":4: leaders: need at least 2 leaders"),
    "unknown_leader": (GOOD.replace("leaders: [1, 2]", "leaders: [1, 9]"), r":4: leaders: unknown agent 9"),
    "no_frame": (GOOD.replace("frame: ned\n", ""), r"frame: missing"),
    "bad_frame": (GOOD.replace("frame: ned", "frame: xyz"), r":2: frame: must be 'ned' or 'enu'"),
    "disconnected": ("name: d\nframe: ned\nagents: [1, 2, 3, 4]\nleaders: [1, 2]\nedges:\n  - [1, 2, [1, 0]]\n  - [3, 4, [1, 0]]\n",
                     r"graph is disconnected; agents \[3, 4\]"),
    "non_unique": ("name: s\nframe: ned\nagents: [1, 2, 3, 4]\nleaders: [1, 2]\nedges:\n  - [1, 2, [1, 0]]\n  - [2, 3, [0, 1]]\n"
                   "  - [3, 4, [-1, 0]]\n  - [4, 1, [0, -1]]\n", r"not unique: B_ff is singular .*under-constrained followers: \[3, 4\]"),
    "mixed_dim": (GOOD.replace("[1, 3, [0, 1]]", "[1, 3, [0, 1, 0]]"), r"edges\[1\] \(1, 3\): bearing must be 2 finite numbers"),
    "bad_yaml": ("name: [unclosed\n", r"invalid YAML"),
    "unknown_field": (GOOD + "colour: red\n", r":9: colour: unknown field"),
    "bad_edge": (GOOD.replace("[1, 3, [0, 1]]", "[1, 'x']"), r":7: edges\[1\]: must be \[i, j\]"),
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_each_bad_file_has_its_own_message(tmp_path, kind):
    text, pattern = BAD[kind]
    path = tmp_path / f"{kind}.yaml"
    path.write_text(text)
    with pytest.raises(FormationError, match=pattern) as info:
        load_formation(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "\n" not in msg


def test_messages_differ_between_kinds(tmp_path):
    seen = set()
    for kind, (text, _) in BAD.items():
        path = tmp_path / "f.yaml"
        path.write_text(text)
        with pytest.raises(FormationError) as info:
            load_formation(path)
        seen.add(str(info.value))
    assert len(seen) == len(BAD)


def test_normalize_flag_accepts_non_unit(tmp_path):
    path = tmp_path / "n.yaml"
    path.write_text(GOOD.replace("[1, 3, [0, 1]]", "[1, 3, [0, 2]]") + "normalize: true\n")
    f = load_formation(path)
    assert f.desired_bearing(3, 1).tolist() == [0.0, -1.0]


def test_bearings_from_nominal_positions(tmp_path):
    path = tmp_path / "nom.yaml"
    path.write_text(textwrap.dedent("""\
        frame: enu
        agents: [1, 2, 3]
        leaders: [1, 2]
        edges: [[1, 2], [2, 3], [1, 3]]
        nominal_positions: {1: [0, 0, 0], 2: [2, 0, 0], 3: [0, 0, 3]}
        """))
    f = load_formation(path)
    assert f.desired_bearing(1, 3).tolist() == [0.0, 0.0, 1.0]
    assert f.target()[2].tolist() == pytest.approx([0, 0, 3])


def run_check(*args):
    return subprocess.run([sys.executable, "-m", "offboard.cli", "check", *args], capture_output=True, text=True)


def test_check_cli_valid_cube():
    r = run_check("configs/formations/cube.yaml")
    assert r.returncode == 0, r.stderr
    assert "8 agents, 11 edges" in r.stdout and "lambda_min(B_ff) = 0.0454" in r.stdout
    assert "unique" in r.stdout and "+4.000" in r.stdout


def test_check_cli_invalid_exits_2_with_one_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(BAD["contradicting"][0])
    r = run_check(str(path))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "contradicts edge" in lines[0] and "Traceback" not in r.stderr
