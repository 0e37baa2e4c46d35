"""The dependency rules of docs/architecture.md, checked on the source: every import statement of
every module of offboard/ and sim_bridge/ (also those inside functions), read with ast, and the
modules importing the simulator's server really loads.

- sim_bridge (the other side of the wire) never imports the daemon, the MAVLink link, the
  controllers, the offline runner (offboard.offline) or the demo, directly or through another module.
- offboard/core (the I/O-free foundation of both sides) imports none of those, nor sim_bridge,
  nor I/O (sockets, asyncio, pymavlink, MAVSDK, processes, YAML), nor opens files.
- offboard/control (the control laws) imports no I/O.
- One of each: no Setpoint class outside offboard.core.setpoint (the simulator flies the core
  type too; its physics keeps only integer kind codes), no ENU<->NED matrix or x/y swap outside
  offboard.core.rotation, no SET_POSITION_TARGET type-mask bits outside offboard.core.setpoint.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("offboard", "sim_bridge")

CONTROL_SIDE = ("offboard.daemon", "offboard.daemon_cli", "offboard.mavlink", "offboard.control", "offboard.offline",
                "offboard.demo")
IO = ("socket", "asyncio", "selectors", "subprocess", "multiprocessing", "threading", "pymavlink", "mavsdk",
      "serial", "yaml", "urllib", "http", "requests", "shutil", "tempfile", "sqlite3")
FILE_CALLS = {"open", "read_text", "read_bytes", "write_text", "write_bytes"}  # open() or Path I/O

# The config mechanism (issue 10) is placed in the core by design; it is the one module there that
# reads files (YAML with line numbers). Everything else in the core stays I/O-free.
CORE_IO_ALLOWED: dict = {}  # the core reads no file (offboard/configfile.py, the config loader, is outside it)

RULES = {  # importer prefix -> forbidden import prefixes
    "sim_bridge": CONTROL_SIDE,
    "offboard.core": CONTROL_SIDE + ("sim_bridge", "offboard.bearings") + IO,
    "offboard.control": IO + ("offboard.daemon", "offboard.mavlink", "sim_bridge"),
}


def under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = modules()


def imports(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported module, line) of every import in the module, relative imports resolved; for
    ``from a import b`` both ``a`` and ``a.b`` (b may be a module)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno))
            out += [(f"{mod}.{a.name}", node.lineno) for a in node.names if a.name != "*"]
    return out


def file_calls(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
            if name in FILE_CALLS:
                out.append((name, node.lineno))
    return out


def rules_for(name: str) -> tuple[str, ...]:
    return next((rule for prefix, rule in RULES.items() if under(name, prefix)), ())


def allowed(importer: str, imported: str) -> bool:
    ok = CORE_IO_ALLOWED.get(importer, set())
    return any(under(imported, x) for x in ok)


def where(path: Path, line: int) -> str:
    return f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{line}"


def direct_violations() -> list[str]:
    bad = []
    for name, path in MODULES.items():
        forbidden = rules_for(name)
        for mod, line in imports(name, path):
            hit = next((f for f in forbidden if under(mod, f)), None)
            if hit and not allowed(name, mod):
                bad.append(f"{where(path, line)}: {name} imports {mod} (forbidden: {hit})")
        if under(name, "offboard.core") and "file" not in CORE_IO_ALLOWED.get(name, set()):
            bad += [f"{where(path, line)}: {name} calls {call}() (file I/O in the core)"
                    for call, line in file_calls(path)]
    return bad


def project_imports(name: str) -> set[str]:
    """The project modules ``name`` makes Python load: each import's module and its parent packages."""
    out = set()
    for mod, _ in imports(name, MODULES[name]):
        parts = mod.split(".")
        for i in range(1, len(parts) + 1):
            m = ".".join(parts[:i])
            if m in MODULES and m != name:
                out.add(m)
    return out


def reach(start: str) -> dict[str, list[str]]:
    """Every project module loaded, transitively, with the import chain from ``start``."""
    chains = {start: [start]}
    todo = [start]
    while todo:
        cur = todo.pop()
        for m in sorted(project_imports(cur)):
            if m not in chains:
                chains[m] = chains[cur] + [m]
                todo.append(m)
    return chains


def test_the_scan_sees_the_real_modules():
    for name in ("sim_bridge.server", "sim_bridge.links", "sim_bridge.dispatch", "sim_bridge.dynamics",
                 "sim_bridge.world_loader", "offboard.core.rotation", "offboard.core.layout", "offboard.control"):
        assert name in MODULES
    assert ("sim_bridge.links", 1) not in imports("sim_bridge.server", MODULES["sim_bridge.server"])
    assert any(m == "sim_bridge.links" for m, _ in imports("sim_bridge.server", MODULES["sim_bridge.server"]))
    rel = {m for m, _ in imports("offboard.core.camera_model", MODULES["offboard.core.camera_model"])}
    assert "offboard.core.rotation" in rel  # "from . import rotation" resolved
    # the closure follows lazy imports: the old sim_bridge/world.py -> offboard.offline.scenario chain
    # reached the controllers (scenario.py imports offboard.control.gains inside a function)
    assert "offboard.control" in reach("offboard.offline.scenario")


def test_the_scan_catches_a_forbidden_import(tmp_path, monkeypatch):
    p = tmp_path / "bad.py"
    p.write_text("import os\n\ndef f():\n    from offboard.mavlink import link\n    return open('x')\n")
    assert ("offboard.mavlink.link", 4) in imports("sim_bridge.bad", p)
    assert ("open", 5) in file_calls(p)
    core = tmp_path / "core_bad.py"
    core.write_text("import numpy\nfrom offboard.core import rotation\nimport yaml\n")
    monkeypatch.setitem(MODULES, "sim_bridge.bad", p)
    monkeypatch.setitem(MODULES, "offboard.core.bad", core)
    found = [b.split(": ", 1)[1] for b in direct_violations()]
    assert [b for b in found if b.split(" ", 1)[0] in ("sim_bridge.bad", "offboard.core.bad")] == [
        "sim_bridge.bad imports offboard.mavlink (forbidden: offboard.mavlink)",
        "sim_bridge.bad imports offboard.mavlink.link (forbidden: offboard.mavlink)",
        "offboard.core.bad imports yaml (forbidden: yaml)"]


def test_no_forbidden_direct_import():
    bad = direct_violations()
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_no_forbidden_import_through_other_modules():
    """Through shims and helper modules too: the closure of what each sim_bridge and core module loads."""
    bad = []
    for name in MODULES:
        forbidden = rules_for(name)
        if not (under(name, "sim_bridge") or under(name, "offboard.core")):
            continue
        for m, chain in reach(name).items():
            hit = next((f for f in forbidden if under(m, f)), None)
            if hit:
                bad.append(f"{name} loads {m} (forbidden: {hit}) via {' -> '.join(chain)}")
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_importing_the_simulator_server_loads_no_controller_link_or_daemon():
    code = ("import json, sys; import sim_bridge.server, sim_bridge.world_loader, sim_bridge.cli; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith(('offboard', 'sim_bridge', 'mavsdk')))))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout)
    assert "sim_bridge.server" in loaded and "sim_bridge.dispatch" in loaded
    bad = [m for m in loaded if any(under(m, f) for f in CONTROL_SIDE + ("mavsdk",))]
    assert not bad, f"importing sim_bridge.server loads {bad}"


# ---------------------------------------------------------------- one of each (issue 10)

ENU_NED = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]


def _literal(node):
    try:
        return ast.literal_eval(node)
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        return None


def _as_floats(v):
    if isinstance(v, (list, tuple)) and len(v) == 3 and all(isinstance(r, (list, tuple)) and len(r) == 3 for r in v):
        try:
            return [[float(x) for x in r] for r in v]
        except (TypeError, ValueError):
            return None
    return None


def one_of_each_violations(mods: dict[str, Path] | None = None) -> list[str]:
    """A Setpoint class outside offboard.core.setpoint; an ENU<->NED matrix literal or the
    (y, x, -z) index swap outside offboard.core.rotation; SET_POSITION_TARGET type-mask bits
    (IGNORE_* / IGN_*) defined outside offboard.core.setpoint."""
    bad = []
    for name, path in (mods or MODULES).items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and node.name == "Setpoint" and name != "offboard.core.setpoint":
                bad.append(f"{where(path, node.lineno)}: {name} defines its own Setpoint (use offboard.core.setpoint)")
            if name == "offboard.core.rotation":
                continue
            if isinstance(node, (ast.List, ast.Tuple)) and _as_floats(_literal(node)) == ENU_NED:
                bad.append(f"{where(path, node.lineno)}: {name} writes the ENU<->NED matrix (use offboard.core.rotation)")
            if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Tuple) and any(
                    _literal(e) == [1, 0, 2] for e in node.slice.elts if isinstance(e, ast.List)):
                bad.append(f"{where(path, node.lineno)}: {name} swaps x/y itself (use offboard.core.rotation.enu_to_ned)")
            if name != "offboard.core.setpoint" and isinstance(node, ast.Assign):
                for t in node.targets:
                    names = [t] if isinstance(t, ast.Name) else list(t.elts) if isinstance(t, ast.Tuple) else []
                    for n in names:
                        if isinstance(n, ast.Name) and n.id.startswith(("IGNORE_", "IGN_")):
                            bad.append(f"{where(path, node.lineno)}: {name} defines the type-mask bit {n.id} "
                                       "(import it from offboard.core.setpoint)")
    return bad


def test_one_setpoint_type_one_enu_ned_one_set_of_mask_bits():
    bad = one_of_each_violations()
    assert not bad, "\n".join(bad)


def test_the_one_of_each_scan_catches_copies(tmp_path):
    p = tmp_path / "copy.py"
    p.write_text("import numpy as np\nM = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]])\n"
                 "def f(v):\n    return v[..., [1, 0, 2]] * np.array([1.0, 1.0, -1.0])\n"
                 "IGN_POS, IGN_VEL = 7, 56\n\nclass Setpoint:\n    pass\n")
    bad = [b.split(": ", 1)[1] for b in one_of_each_violations({"sim_bridge.copy": p})]
    assert sorted(b.split(" (")[0] for b in bad) == [
        "sim_bridge.copy defines its own Setpoint", "sim_bridge.copy defines the type-mask bit IGN_POS",
        "sim_bridge.copy defines the type-mask bit IGN_VEL", "sim_bridge.copy swaps x/y itself",
        "sim_bridge.copy writes the ENU<->NED matrix"], bad
