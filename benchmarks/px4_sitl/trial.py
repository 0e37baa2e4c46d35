"""One formation flight on real PX4 SITL: N fresh SIH instances, `offboard camera` (recording
estimate and SIH truth), one `offboard run` daemon per vehicle; metrics into OUT/trial.json.

    python benchmarks/px4_sitl/trial.py --setup benchmarks/px4_sitl/setups.yaml --setup-name square \
        --law-name plain_velocity --out /tmp/trial1

Runs itself in a private network namespace (root), so the host's MAVLink ports are untouched.
``--backend sim`` flies the built-in simulator instead (`offboard sim` on a free port offset, the
setup's homes on the ground, estimate error and delay on; no namespace), with the same camera,
daemons and metrics; its one process is the 'px4' CPU entry.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from metrics import trial_metrics  # noqa: E402

from offboard import px4_sitl  # noqa: E402
from offboard.demo.setup import swarm_documents  # noqa: E402
from offboard.ports import find_free_offset  # noqa: E402


def load_named(path: Path, section: str, name: str) -> dict:
    data = yaml.safe_load(path.read_text())
    try:
        return data[section][name]
    except KeyError:
        known = ", ".join(data.get(section, {}))
        raise SystemExit(f"{path}: {section}: no {name!r} (known: {known})") from None


def cpu_seconds(pid: int) -> float:
    """utime + stime of a live process, from /proc (0 when gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_rusage(proc: subprocess.Popen, timeout: float) -> tuple[int, float]:
    """Wait for a child; returns (exit code, CPU seconds it used). Killed after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return proc.returncode, ru.ru_utime + ru.ru_stime
        time.sleep(0.1)
    proc.kill()
    _, status, ru = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, ru.ru_utime + ru.ru_stime


def sim_estimate(spec: dict | None) -> dict:
    """The world's ``estimate`` section from a setup's ``sim_estimate`` (EstimateParams fields;
    ``preset: sih_hover`` starts from EstimateParams.sih_hover() instead of the defaults)."""
    import dataclasses

    from sim_bridge.estimator import EstimateParams
    spec = dict(spec or {})
    out: dict = {"enabled": True}
    if spec.pop("preset", None) == "sih_hover":
        out.update({k: (list(v) if isinstance(v, tuple) else v)
                    for k, v in dataclasses.asdict(EstimateParams.sih_hover()).items()})
    out.update(spec)
    return out


class SimSwarm:
    """The built-in simulator in place of SihSwarm (--backend sim): one `offboard sim` on port offset
    ``offset`` (sysid k+1, truth on 19410+offset+k), vehicles on the ground at ``homes_ne``, disarmed,
    estimate error and delay on; the world YAML is written to ``rundir/world.yaml``."""

    def __init__(self, formation: Path, homes_ne, rundir: Path, offset: int, params: dict, seed: int | None,
                 estimate: dict | None = None):
        from sim_bridge.params import PX4_PARAMS
        known = {p.name for p in PX4_PARAMS}
        self.skipped_params = sorted(set(params) - known)
        self.rundir, self.offset, self.seed, self.formation = rundir, offset, seed, formation
        self.world = rundir / "world.yaml"
        world = {"description": "benchmarks/px4_sitl/trial.py --backend sim: the setup's homes, on the ground",
                 "origin": dict(zip(("lat", "lon", "alt"), px4_sitl.DEFAULT_HOME)),
                 "spawn": {"airborne": False, "frame": "ned", "positions": [[float(h[0]), float(h[1])] for h in homes_ne]},
                 "estimate": sim_estimate(estimate), "delay": {"enabled": True},
                 "params": {k: v for k, v in params.items() if k in known}}
        rundir.mkdir(parents=True, exist_ok=True)
        self.world.write_text(yaml.safe_dump(world, sort_keys=False, default_flow_style=None))
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 30.0) -> float:
        t0 = time.monotonic()
        log = self.rundir / "sim.log"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "offboard.cli", "sim", "--formation", str(self.formation), "--scenario",
             str(self.world), "--port-offset", str(self.offset), "--no-camera",
             *(["--seed", str(self.seed)] if self.seed is not None else [])],
            stdout=open(log, "wb"), stderr=subprocess.STDOUT, cwd=ROOT)
        while b"sim_bridge: running" not in log.read_bytes():
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                self.stop()
                raise SystemExit(f"offboard sim did not start: {log.read_text(errors='replace')[-500:]}")
            time.sleep(0.1)
        return time.monotonic() - t0

    def pids(self) -> list[int]:
        return [self.proc.pid] if self.proc is not None else []

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def run_trial(setup: dict, law: dict, out: Path, *, duration: float, lead: float, first: int | None,
              build: Path | None, camera_args: list[str], seed: int | None, host_network: bool = False,
              backend: str = "px4") -> dict:
    out = Path(out).resolve()  # PX4 runs from its own working folder: every path absolute
    out.mkdir(parents=True, exist_ok=True)
    formation = (ROOT / setup["formation"]).resolve()
    homes = [tuple(h) for h in setup["homes"]]
    n = len(homes)
    sim = backend == "sim"
    if sim:  # no PX4, no namespace: `first` is the simulator's port offset, sysids are k+1
        first = find_free_offset(n) if first is None else first
    else:
        build = build or px4_sitl.find_build()
        if build is None:
            raise SystemExit(px4_sitl.why_unavailable())
        if not host_network:
            px4_sitl.enter_private_network()
        first = px4_sitl.free_first_index(n) if first is None else first
        if first is None:
            raise SystemExit(f"no {n} free PX4 instance indices in 0..{px4_sitl.MAX_INDEX}")
    sysid0 = 1 if sim else first + 1
    homes_ned = np.array([[h[0], h[1], 0.0] for h in homes])
    docs = swarm_documents(formation, port_offset=first, law=law["law"], setpoint=law.get("setpoint", "velocity"),
                           rate_hz=law.get("rate_hz", 50.0), gains=law.get("gains"), homes=homes_ned,
                           altitude=setup.get("altitude", 5.0), log_dir=str(out / "logs"), host="127.0.0.1",
                           extra=law.get("extra"))
    cfg_paths = []
    for k, doc in enumerate(docs):
        doc["vehicle"]["sysid"] = sysid0 + k
        if "leader_kp" in law:
            doc["control"]["leader_kp"] = law["leader_kp"]
        p = out / f"drone{doc['vehicle']['id']}.yaml"
        p.write_text(yaml.safe_dump(doc, sort_keys=False))
        cfg_paths.append(p)
    ids = [d["vehicle"]["id"] for d in docs]
    sysid_map = ",".join(f"{sysid0 + k}:{a}" for k, a in enumerate(ids))

    if sim:
        swarm = SimSwarm(formation, homes, out / "sim", first, setup.get("px4_params", {}), seed,
                         setup.get("sim_estimate"))
    else:
        swarm = px4_sitl.SihSwarm(build, homes, out / "px4", first=first, params=setup.get("px4_params", {}))
    result: dict = {"setup": setup, "law": law, "backend": backend, "first_index": first, "duration": duration,
                    "ids": ids}
    if sim:
        result["sim_port_offset"] = first
        result["sim_skipped_params"] = swarm.skipped_params
    t_boot = swarm.start()
    result["px4_ready_s"] = round(t_boot, 2)
    version = out / "px4" / "px4" / "VERSION"
    if not sim and version.exists():
        result["px4_version"] = version.read_text().split(",")[0].strip()
    procs: list[subprocess.Popen] = []
    try:
        cam_log = open(out / "camera.log", "wb")
        camera = subprocess.Popen(
            [sys.executable, "-m", "offboard.cli", "camera", "--formation", str(formation), "--port-offset", str(first),
             "--sysid-map", sysid_map, "--record", str(out / "record.csv"), "--stats-every", "5",
             # PX4 instance i: GCS link to 14550 whatever i, truth to 19410+i = 19410 + sysid - 1
             *([] if sim else ["--gcs-port", "14550", "--truth-port", "19410"]),
             *(["--seed", str(seed)] if seed is not None else []), *camera_args],
            stdout=cam_log, stderr=subprocess.STDOUT, cwd=ROOT)
        procs.append(camera)
        time.sleep(1.0)
        start_at = time.time() + lead
        result["start_at"] = start_at
        daemons = []
        for p in cfg_paths:
            log = open(out / f"{p.stem}.out", "wb")
            daemons.append(subprocess.Popen(
                [sys.executable, "-m", "offboard.cli", "run", str(p), "--start-at", f"{start_at:.3f}",
                 "--duration", f"{duration:g}", "--log", str(out / "logs" / f"{p.stem}.csv")],
                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT))
        procs += daemons
        px4_cpu0 = [cpu_seconds(pid) for pid in swarm.pids()]
        wall0 = time.monotonic()
        rc_cpu = [wait_rusage(d, lead + duration + 60.0) for d in daemons]
        wall = time.monotonic() - wall0
        px4_cpu = [cpu_seconds(pid) - c0 for pid, c0 in zip(swarm.pids(), px4_cpu0)]
        camera.send_signal(signal.SIGINT)
        cam_rc, cam_cpu = wait_rusage(camera, 10.0)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        swarm.stop()
        shutil.rmtree(out / "px4" / "px4", ignore_errors=True)  # the unpacked package; PX4's logs stay
    summaries = []
    for p in cfg_paths:
        lines = (out / f"{p.stem}.out").read_text(errors="replace").strip().splitlines()
        try:
            summaries.append(json.loads(lines[-1]))
        except (IndexError, json.JSONDecodeError):
            summaries.append({"error": lines[-1] if lines else "no output"})
    result["daemons"] = [{"id": a, "exit_code": rc, "cpu_s": round(cpu, 2), "summary": s}
                         for a, (rc, cpu), s in zip(ids, rc_cpu, summaries)]
    result["camera"] = {"exit_code": cam_rc, "cpu_s": round(cam_cpu, 2)}
    result["cpu_percent"] = {
        "px4": [round(100 * c / wall, 1) for c in px4_cpu],
        "daemons": [round(100 * cpu / wall, 1) for _, cpu in rc_cpu],
        "camera": round(100 * cam_cpu / wall, 1)}
    result["metrics"] = trial_metrics(out / "record.csv", formation, ids, start_at, duration,
                                      daemon_logs=[out / "logs" / f"{p.stem}.csv" for p in cfg_paths])
    (out / "trial.json").write_text(json.dumps(result, indent=1, default=float))
    return result


def main(argv=None) -> int:
    # SIGTERM (run.py stopped, CI timeout) unwinds through run_trial's finally: PX4 and children stop
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--setup", type=Path, default=Path(__file__).with_name("setups.yaml"))
    p.add_argument("--setup-name", default="square")
    p.add_argument("--law-name", default="plain_velocity")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--duration", type=float, default=60.0, help="mission seconds (default 60)")
    p.add_argument("--lead", type=float, default=25.0, help="seconds from daemon start to mission start (climb)")
    p.add_argument("--first-index", type=int, default=None, help="first PX4 instance index (default: lowest free); "
                   "--backend sim: the port offset (default: a free one)")
    p.add_argument("--px4-build", type=Path, default=None, help=f"PX4 build or package (default ${px4_sitl.ENV_BUILD} "
                                                                 f"or the shared package)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--host-network", action="store_true", help="do not isolate (ports must be free)")
    p.add_argument("--camera-arg", action="append", default=[], help="extra argument for offboard camera")
    p.add_argument("--backend", choices=("px4", "sim"), default="px4",
                   help="px4: real PX4 SIH (default); sim: the built-in simulator (offboard sim) on a free port offset")
    a = p.parse_args(argv)
    setup = load_named(a.setup, "setups", a.setup_name)
    setup["name"] = a.setup_name
    law = load_named(a.setup, "laws", a.law_name)
    law["name"] = a.law_name
    camera_args = list(law.get("camera", [])) + list(setup.get("camera", [])) + a.camera_arg
    res = run_trial(setup, law, a.out, duration=a.duration, lead=a.lead, first=a.first_index, build=a.px4_build,
                    camera_args=camera_args, seed=a.seed, host_network=a.host_network, backend=a.backend)
    m = res["metrics"]
    print(json.dumps({"law": a.law_name, "steady_truth": m["steady"]["truth"]["follower_edges"],
                      "steady_estimate": m["steady"]["estimate"]["follower_edges"],
                      "min_separation_m": m["min_separation_m"],
                      "exit_codes": [d["exit_code"] for d in res["daemons"]]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
