"""Drone configs: every bad field gives its own file:line: field error; schema and dataclasses agree;
the shipped example configs pass `offboard check`."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from offboard.config import DAEMON_GAINS, SCHEMA_PATH, SECTIONS, config_from_dict, load_config, schema
from offboard.demo.setup import swarm_configs, swarm_documents, write_swarm_configs
from offboard.configfile import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CUBE = ROOT / "configs" / "formations" / "cube.yaml"
EXAMPLES = sorted((ROOT / "configs" / "drones").rglob("*.yaml"))
DRONE_CONFIGS = [p for p in EXAMPLES if isinstance(yaml.safe_load(p.read_text()), dict)
                 and "vehicle" in yaml.safe_load(p.read_text())]

GOOD = f"""\
vehicle:
  id: 3
  sysid: 3
  url: udpin://0.0.0.0:14542
formation: {CUBE}
role: follower
control:
  law: ndo_backstepping
  rate_hz: 50
  setpoint: velocity
  gains:
    k1: 0.5
  min_neighbours: 2
limits:
  max_speed: 3.0
  max_accel: 3.0
geofence:
  min: [-50, -50, -30]
  max: [50, 50, 0]
timeouts:
  bearing_loss_s: 1.0
start:
  altitude: 5.0
bearings:
  source: udp
  port: 15542
reference:
  profile: sinusoid
  velocity: [0, 0, 0.2]
  amplitude: [0.5, 0, 0]
  period_s: 20
on_stop: land
log:
  dir: logs
"""


def write(tmp_path: Path, text: str, name: str = "drone.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_good_config_builds_frozen_dataclasses(tmp_path):
    cfg = load_config(write(tmp_path, GOOD))
    assert cfg.vehicle.id == 3 and cfg.role == "follower" and cfg.formation.name == "cube"
    assert cfg.formation.frame == "ned" and cfg.formation.dim == 3
    # the ENU reference (cube file frame) is converted to NED: ENU x (east) -> NED y
    assert cfg.reference.amplitude == pytest.approx((0.0, 0.5, 0.0))
    assert cfg.reference.velocity == pytest.approx((0.0, 0.0, -0.2))
    assert cfg.control.controller_gains(cfg.limits)["k1"] == 0.5
    assert cfg.on_stop == "land" and cfg.log_dir == tmp_path / "logs"
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.on_stop = "hold"  # type: ignore[misc]
    shifted = cfg.with_port_offset(100)
    assert shifted.vehicle.url == "udpin://0.0.0.0:14642" and shifted.bearings.port == 15642


# (what to replace in GOOD, the field the error must name, the line it must point at, a phrase)
BAD = [
    ("  id: 3\n", "  id: 99\n", "vehicle.id", 2, "not in formation"),
    ("  id: 3\n", "  id: three\n", "vehicle.id", 2, "must be an integer"),
    ("  sysid: 3\n", "  sysid: 0\n", "vehicle.sysid", 3, "must be >= 1, got 0"),
    ("  url: udpin://0.0.0.0:14542\n", "  url: tcp://x:1\n", "vehicle.url", 4, "unknown scheme"),
    ("role: follower\n", "role: leader\n", "role", 6, "contradicts"),
    ("  law: ndo_backstepping\n", "  law: pid\n", "control.law", 8, "must be one of"),
    ("  rate_hz: 50\n", "  rate_hz: 0\n", "control.rate_hz", 9, "must be > 0, got 0"),
    ("  setpoint: velocity\n", "  setpoint: attitude\n", "control.setpoint", 10, "must be one of"),
    ("    k1: 0.5\n", "    k1: -1\n", "control.gains.k1", 12, "must be > 0"),
    ("    k1: 0.5\n", "    kk: 1\n", "control.gains.kk", 12, "unknown gain"),
    ("  min_neighbours: 2\n", "  min_neighbours: 9\n", "control.min_neighbours", 13, "exceeds"),
    ("  max_speed: 3.0\n", "  max_speed: -3\n", "limits.max_speed", 15, "must be > 0, got -3"),
    ("  max: [50, 50, 0]\n", "  max: [50, -60, 0]\n", "geofence.max", 19, "must exceed"),
    ("  max: [50, 50, 0]\n", "  max: [50, 50]\n", "geofence.max", 19, "must be a list of 3 numbers"),
    ("  bearing_loss_s: 1.0\n", "  bearing_loss_s: 0\n", "timeouts.bearing_loss_s", 21, "must be > 0"),
    ("  altitude: 5.0\n", "  altitude: 40.0\n", "start.altitude", 23, "outside the geofence"),
    ("  source: udp\n", "  source: radio\n", "bearings.source", 25, "must be one of"),
    ("  port: 15542\n", "  port: 70000\n", "bearings.port", 26, "must be <= 65535, got 70000"),
    ("  profile: sinusoid\n", "  profile: zigzag\n", "reference.profile", 28, "must be one of"),
    ("  amplitude: [0.5, 0, 0]\n", "  amplitude: [5, 0, 0]\n", "reference", 27, "exceeds limits.max_speed"),
    ("on_stop: land\n", "on_stop: crash\n", "on_stop", 32, "must be one of"),
    ("log:\n", "logs:\n", "logs", 33, "unknown field"),
    (f"formation: {CUBE}\n", "formation: nowhere.yaml\n", "formation", 5, "cannot use"),
]


@pytest.mark.parametrize("old,new,field,line,phrase", BAD, ids=[b[2] + ":" + b[1].strip() for b in BAD])
def test_each_bad_field_names_file_line_field(tmp_path, old, new, field, line, phrase):
    assert old in GOOD
    p = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}:{line}: {field}: "), msg
    assert phrase in msg, msg


def test_missing_required_field(tmp_path):
    p = write(tmp_path, GOOD.replace("  sysid: 3\n", ""))
    with pytest.raises(ConfigError, match=r":1: vehicle.sysid: missing"):
        load_config(p)


def test_invalid_yaml_names_line(tmp_path):
    p = write(tmp_path, GOOD.replace("  rate_hz: 50\n", "  rate_hz: [50\n"))
    with pytest.raises(ConfigError, match=rf"^{p}:10: control.rate_hz: invalid YAML: expected ','"):
        load_config(p)


def test_leader_role_derived_from_formation(tmp_path):
    text = GOOD.replace("  id: 3\n", "  id: 1\n").replace("role: follower\n", "")
    cfg = load_config(write(tmp_path, text))
    assert cfg.role == "leader" and cfg.is_leader


def test_schema_is_generated_from_the_dataclasses():
    """Defaults and ranges are written once (the dataclasses); the shipped schema is their image."""
    shipped = json.loads(SCHEMA_PATH.read_text())
    assert shipped == schema(), "regenerate: python -m offboard.config --write-schema"
    props = shipped["properties"]
    for section, cls in SECTIONS.items():
        sec = props[section]["properties"]
        assert set(sec) == {f.name for f in dataclasses.fields(cls)}, section
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                want = list(f.default) if isinstance(f.default, tuple) else f.default
                assert sec[f.name]["default"] == want, (section, f.name)
    assert set(props) - set(SECTIONS) == {"formation", "role", "on_stop"}
    assert set(props["control"]["properties"]["law"]["enum"]) == set(DAEMON_GAINS)
    # the daemon's gains are valid gains of their laws
    from offboard.control import LAWS
    from offboard.control.gains import gains_from_dict
    for law, gains in DAEMON_GAINS.items():
        gains_from_dict(LAWS[law][1], gains, law)


def test_schema_accepts_the_examples_and_rejects_what_the_loader_rejects(tmp_path):
    """The generated schema is a real JSON Schema that agrees with the loader on types and ranges."""
    jsonschema = pytest.importorskip("jsonschema")
    validator = jsonschema.Draft202012Validator(schema())
    for p in DRONE_CONFIGS:
        assert not list(validator.iter_errors(yaml.safe_load(p.read_text()))), p
    for old, new, field, _line, _phrase in BAD:
        doc = yaml.safe_load(GOOD.replace(old, new, 1))
        if field in ("vehicle.sysid", "control.rate_hz", "bearings.port", "control.law", "logs", "limits.max_speed"):
            assert list(validator.iter_errors(doc)), field


def test_example_configs_pass_offboard_check():
    out = subprocess.run([sys.executable, "-m", "offboard.cli", "check", *map(str, DRONE_CONFIGS)],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    for p in DRONE_CONFIGS:
        assert f"config {p}: OK: vehicle" in out.stdout, p


def test_example_sets_are_complete():
    names = {p.relative_to(ROOT / "configs" / "drones").as_posix() for p in DRONE_CONFIGS}
    assert {f"sim-cube/drone{k}.yaml" for k in range(1, 9)} <= names
    assert {f"px4-sitl/drone{k}.yaml" for k in range(1, 5)} <= names
    assert "template.yaml" in names


def test_check_reports_bad_config_with_exit_2(tmp_path):
    from offboard.check import add_arguments, run
    import argparse

    p = write(tmp_path, GOOD.replace("  rate_hz: 50\n", "  rate_hz: -5\n"))
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert run(parser.parse_args([str(p)])) == 2


def test_swarm_generator(tmp_path):
    homes = [[k * 3.0, 0.0, 0.0] for k in range(8)]
    cfgs = swarm_configs(CUBE, port_offset=200, homes=homes, altitude=5.0)
    assert [c.vehicle.id for c in cfgs] == list(range(1, 9))
    assert [c.vehicle.sysid for c in cfgs] == list(range(1, 9))
    assert cfgs[2].vehicle.url.endswith(":14742") and cfgs[2].bearings.port == 15742
    assert [c.role for c in cfgs[:3]] == ["leader", "leader", "follower"]
    # leader 1 sits at its target place (lowest agent at 5 m) relative to its home
    f = cfgs[0].formation
    shape = f.target()
    shape[:, 2] += -5.0 - shape[:, 2].max()
    assert cfgs[0].reference_config.start_position == pytest.approx(tuple(shape[0] - homes[0]))
    paths = write_swarm_configs(tmp_path, CUBE, port_offset=0)
    assert len(paths) == 8 and load_config(paths[4]).vehicle.id == 5
    docs = swarm_documents(CUBE, extra={"limits": {"max_speed": 2.0}})
    assert config_from_dict(docs[0]).limits.max_speed == 2.0


def test_template_shows_every_field_with_its_default():
    """configs/drones/template.yaml lists every field; where it claims a default, it is the dataclass's."""
    doc = yaml.safe_load((ROOT / "configs" / "drones" / "template.yaml").read_text())
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            assert f.name in doc[section], (section, f.name)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                continue  # vehicle.id, sysid, url: the drone's own
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            want = list(default) if isinstance(default, tuple) else default
            assert doc[section][f.name] == want, (section, f.name, doc[section][f.name], want)
    assert doc["on_stop"] == "hold"
