"""offboard/configfile.py: YAML with line numbers, one ConfigError, frozen dataclasses built from
mappings with their types and ranges checked, the JSON Schema derived from the same dataclasses."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import pytest

from offboard.configfile import ConfigError, LocatedYaml, Rule, build, json_schema, show, spec


@dataclass(frozen=True)
class Inner:
    rate_hz: float = spec(50.0, gt=0, le=1000, doc="loop rate")
    mode: Literal["a", "b"] = "a"
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stamp: float | None = None
    count: int = 1


@dataclass(frozen=True)
class Outer:
    name: str
    inner: Inner = spec(factory=Inner)
    flag: bool = False


TEXT = """\
name: x
inner:
  rate_hz: 20
  mode: b
  point: [1, 2, 3]
flag: true
"""


def doc(text: str) -> LocatedYaml:
    return LocatedYaml.from_text(text, "f.yaml")


def test_builds_frozen_dataclasses_with_defaults_and_lines():
    y = doc(TEXT)
    out = build(Outer, y.data, y)
    assert out == Outer("x", Inner(20.0, "b", (1.0, 2.0, 3.0)), True)
    assert y.lines["inner.mode"] == 4 and y.where("inner.point[2]") == "f.yaml:5: inner.point[2]"
    assert build(Outer, {"name": "y"}, y).inner == Inner()
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.flag = False  # type: ignore[misc]


@pytest.mark.parametrize("old,new,message", [
    ("  rate_hz: 20", "  rate_hz: -1", "f.yaml:3: inner.rate_hz: must be > 0, got -1"),
    ("  rate_hz: 20", "  rate_hz: 2000", "f.yaml:3: inner.rate_hz: must be <= 1000, got 2000"),
    ("  rate_hz: 20", "  rate_hz: .nan", "f.yaml:3: inner.rate_hz: must be a finite number, got nan"),
    ("  rate_hz: 20", "  rate_hz: true", "f.yaml:3: inner.rate_hz: must be a number, got True"),
    ("  mode: b", "  mode: c", "f.yaml:4: inner.mode: must be one of 'a', 'b', got 'c'"),
    ("  point: [1, 2, 3]", "  point: [1, 2]", "f.yaml:5: inner.point: must be a list of 3 numbers, got [1, 2]"),
    ("  point: [1, 2, 3]", "  point: [1, .inf, 3]", "f.yaml:5: inner.point: must be finite numbers, got [1, inf, 3]"),
    ("  point: [1, 2, 3]", "  count: 1.5", "f.yaml:5: inner.count: must be an integer, got 1.5"),
    ("flag: true", "flag: 1", "f.yaml:6: flag: must be true or false, got 1"),
    ("flag: true", "flags: true", "f.yaml:6: flags: unknown field (known: name, inner, flag)"),
    ("name: x\n", "", "f.yaml:1: name: missing (required)"),
    ("inner:\n  rate_hz: 20\n  mode: b\n  point: [1, 2, 3]\n", "inner: [1]\n", "f.yaml:2: inner: must be a mapping, got a list"),
    ("  mode: b", "  mode: b\n  rate_hz: 30", "f.yaml:5: inner.rate_hz: duplicate key (first at line 3)"),
    ("  point: [1, 2, 3]", "  point: [1, 2, 3", "f.yaml:6: inner.point: invalid YAML: expected ',' or ']', but got ':'"),
])
def test_each_error_is_one_line_naming_file_line_field(old, new, message):
    assert old in TEXT
    with pytest.raises(ConfigError) as exc:
        y = doc(TEXT.replace(old, new, 1))
        build(Outer, y.data, y)
    assert str(exc.value) == message


@pytest.mark.parametrize("raw,message", [
    (b"", "f.yaml:1: <document>: empty file"),
    (b"# only a comment\n", "f.yaml:1: <document>: empty file (comments only)"),
    (b"a: 1\n\xff\xfe\n", "f.yaml:2: <document>: not UTF-8 text (byte 0xff at offset 5)"),
    (b"a: 1\nb: \x00\n", "f.yaml:2: <document>: not a text file"),
    (b"a: &x 1\nb: &x 2\n", "f.yaml:2: <document>: invalid YAML: found duplicate anchor 'x' (first at line 1)"),
    (b"a: !!python/object:os.system x\n", "f.yaml:1: <document>: invalid YAML: could not determine a constructor"),
])
def test_whole_file_problems(raw, message):
    with pytest.raises(ConfigError) as exc:
        LocatedYaml.from_text(raw, "f.yaml")
    assert str(exc.value).startswith(message) and "\n" not in str(exc.value)


def test_list_document_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match=r"^f.yaml:1: <document>: must be a YAML mapping with a, b, got a list$"):
        doc("- 1\n- 2\n").mapping("a, b")
    with pytest.raises(ConfigError, match=r":1: <document>: cannot read: No such file"):
        LocatedYaml(tmp_path / "nowhere.yaml")


def test_alias_bomb_is_cheap_and_its_message_short():
    text = "a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol]\n" + "".join(
        f"a{k}: &a{k} [{', '.join([f'*a{k - 1}'] * 10)}]\n" for k in range(1, 10)) + "name: *a9\n"
    y = doc(text)  # indexing visits each node once (10^10 leaves if expanded)
    with pytest.raises(ConfigError) as exc:
        build(Outer, {"name": y.data["name"]}, y)
    assert len(str(exc.value)) < 200 and str(exc.value).endswith("...")
    assert show([1, "x", {"k": None}]) == "[1, 'x', {'k': None}]"


def test_rules_overlay_for_dataclasses_defined_elsewhere():
    @dataclass(frozen=True)
    class Plain:
        speed: float = 3.0

    y = doc("speed: 0\n")
    assert build(Plain, y.data, y).speed == 0.0
    with pytest.raises(ConfigError, match=r"^f.yaml:1: speed: must be > 0, got 0$"):
        build(Plain, y.data, y, rules={Plain: {"speed": Rule(gt=0)}})
    assert json_schema(Plain, {Plain: {"speed": Rule(gt=0)}})["properties"]["speed"]["exclusiveMinimum"] == 0


def test_schema_carries_types_defaults_ranges_and_required():
    s = json_schema(Outer)
    assert s["required"] == ["name"] and s["additionalProperties"] is False
    inner = s["properties"]["inner"]["properties"]
    assert inner["rate_hz"] == {"type": "number", "exclusiveMinimum": 0, "maximum": 1000, "default": 50.0,
                                "description": "loop rate"}
    assert inner["mode"] == {"enum": ["a", "b"], "default": "a"}
    assert inner["point"]["minItems"] == inner["point"]["maxItems"] == 3 and inner["point"]["default"] == [0, 0, 0]
    assert inner["stamp"] == {"type": ["number", "null"], "default": None}
    assert math.isclose(build(Outer, {"name": "n", "inner": {"stamp": 5}}, doc("a: 1\n")).inner.stamp, 5.0)
