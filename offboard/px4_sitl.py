"""Start N real PX4 SITL SIH quadrotors (airframe 10040) as child processes, in a private network
namespace, for flight tests and benchmarks (docs/px4-sitl.md).

PX4 is never a dependency: ``find_build()`` looks at ``$PX4_SITL_BUILD`` (a ``px4_sitl_default``
build folder, or a .tar.gz package of its ``bin/`` and ``etc/``) and then at the prebuilt package
of ``../shared/px4-sitl/`` beside the checkout. Instance i (MAV_SYS_ID i+1) binds its offboard
link on 14580+i and sends to 14540+i, its GCS link to 14550 and its SIH truth
(HIL_STATE_QUATERNION, 25 Hz) to 19410+i. PX4's lock files ``/tmp/px4_lock-i`` are machine-wide
(not per namespace): ``free_first_index`` finds indices nobody holds.
"""

from __future__ import annotations

import ctypes
import fcntl
import math
import os
import shutil
import subprocess
import tarfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ENV_BUILD = "PX4_SITL_BUILD"
SHARED_PACKAGE_GLOB = "px4-sitl-sih-*.tar.gz"
DEFAULT_HOME = (47.397742, 8.545594, 489.4)  # PX4's default SITL home (lat, lon, AMSL m)
HOME_RADIUS_M = 6378137.0  # metres -> degrees for the homes, as ../shared/px4-sitl/start-sih.sh
MAX_INDEX = 9  # for i > 9 every PX4 instance sends its offboard link to 14549
CLONE_NEWNET = 0x40000000


class SitlError(RuntimeError):
    """PX4 SITL could not be found, isolated or started (the message says which and why)."""


def repo_root() -> Path:
    return Path(__file__).resolve().parent.parent


def find_build() -> Path | None:
    """``$PX4_SITL_BUILD``, else the shared prebuilt package beside the checkout, else None."""
    env = os.environ.get(ENV_BUILD)
    if env:
        return Path(env)
    shared = repo_root().parent / "shared" / "px4-sitl"
    found = sorted(shared.glob(SHARED_PACKAGE_GLOB)) if shared.is_dir() else []
    return found[-1] if found else None


def why_unavailable() -> str | None:
    """None when PX4 SITL can be flown here, else the reason (for a pytest skip)."""
    build = find_build()
    if build is None:
        return (f"no PX4 SITL build: set {ENV_BUILD} to a px4_sitl_default build folder or package "
                f"(the shared package ../shared/px4-sitl/{SHARED_PACKAGE_GLOB} is absent)")
    if not build.exists():
        return f"{ENV_BUILD}={build}: no such file or folder"
    if shutil.which("ip") is None:
        return "the 'ip' command (iproute2) is missing: cannot bring up loopback in a private network namespace"
    return None


def unpack(build: Path, rundir: Path) -> Path:
    """A folder with ``bin/px4`` and ``etc/``: ``build`` itself, or the package unpacked into rundir."""
    build = Path(build)
    if build.is_file():
        dest = rundir / "px4"
        dest.mkdir(parents=True, exist_ok=True)
        with tarfile.open(build) as tar:
            tar.extractall(dest, filter="data")
        build = dest
    if not (build / "bin" / "px4").is_file():
        raise SitlError(f"{build}: no bin/px4 (not a px4_sitl_default build folder or package)")
    return build


def enter_private_network() -> None:
    """Move this process (and its future children) into a new network namespace with only ``lo``.
    Needs CAP_SYS_ADMIN (root); the host's ports are then invisible and untouched."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.unshare(CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise SitlError(f"unshare(CLONE_NEWNET) failed: {os.strerror(err)} (needs root; or run with --host-network "
                        f"on a machine where ports 14540-14589, 14550, 18570+ and 19410+ are free)")
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)


def index_is_free(i: int) -> bool:
    """True when no PX4 holds ``/tmp/px4_lock-i`` (a POSIX record lock)."""
    path = Path(f"/tmp/px4_lock-{i}")
    if not path.exists():
        return True
    try:
        with open(path, "a") as f:
            fcntl.lockf(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.lockf(f, fcntl.LOCK_UN)
        return True
    except OSError:
        return False


def free_first_index(n: int) -> int | None:
    """The lowest k such that instances k..k+n-1 are free and <= MAX_INDEX, else None."""
    for k in range(0, MAX_INDEX - n + 2):
        if all(index_is_free(i) for i in range(k, k + n)):
            return k
    return None


def home_latlon(north: float, east: float, home=DEFAULT_HOME) -> tuple[float, float]:
    lat0, lon0, _ = home
    lat = lat0 + math.degrees(north / HOME_RADIUS_M)
    lon = lon0 + math.degrees(east / (HOME_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon


@dataclass
class SihSwarm:
    """N SIH instances ``first .. first+n-1`` with homes ``homes_ne`` (metres north, east of PX4's
    default home), working folders under ``rundir``. ``start()`` returns once every instance logged
    "Ready for takeoff"; ``stop()`` ends exactly the processes it started."""

    build: Path
    homes_ne: list
    rundir: Path
    first: int = 0
    params: dict = field(default_factory=dict)  # PX4 parameters set at boot (param set NAME VALUE)
    procs: list = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.homes_ne)

    def log_path(self, k: int) -> Path:
        return self.rundir / f"instance_{self.first + k}" / "px4.log"

    def start(self, timeout: float = 90.0) -> float:
        """Start every instance and wait until ready; returns the seconds it took."""
        for i in range(self.first, self.first + self.n):
            if not index_is_free(i):
                raise SitlError(f"PX4 instance index {i} is taken on this machine (/tmp/px4_lock-{i}); "
                                f"choose another first index")
        self.rundir = Path(self.rundir).resolve()
        build = unpack(Path(self.build).resolve(), self.rundir)
        t0 = time.monotonic()
        for k, (north, east) in enumerate(self.homes_ne):
            i = self.first + k
            wd = self.rundir / f"instance_{i}"
            wd.mkdir(parents=True, exist_ok=True)
            lat, lon = home_latlon(north, east)
            env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx",
                       PX4_HOME_LAT=f"{lat:.9f}", PX4_HOME_LON=f"{lon:.9f}", PX4_HOME_ALT=str(DEFAULT_HOME[2]))
            log = open(self.log_path(k), "wb")
            self.procs.append(subprocess.Popen([str(build / "bin" / "px4"), "-i", str(i), "-d", str(build / "etc")],
                                               cwd=wd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                               stdin=subprocess.DEVNULL, start_new_session=True))
            log.close()
        pending = set(range(self.n))
        while pending:
            for k in sorted(pending):
                text = self.log_path(k).read_text(errors="replace")
                if "Ready for takeoff" in text:
                    pending.discard(k)
                elif self.procs[k].poll() is not None:
                    tail = "\n".join(text.splitlines()[-8:])
                    self.stop()
                    raise SitlError(f"PX4 instance {self.first + k} exited (code {self.procs[k].returncode}):\n{tail}")
            if pending and time.monotonic() - t0 > timeout:
                self.stop()
                raise SitlError(f"PX4 instance(s) {sorted(self.first + k for k in pending)} not ready after {timeout:g} s")
            time.sleep(0.25)
        for k in range(self.n):
            for name, value in self.params.items():
                self.shell(k, f"param set {name} {value}")
        return time.monotonic() - t0

    def shell(self, k: int, command: str) -> str:
        """Run one PX4 shell command on instance k (``px4-<cmd>`` client, talks over /tmp/px4-sock-i)."""
        build = self.rundir / "px4" if (self.rundir / "px4" / "bin").is_dir() else Path(self.build)
        cmd, *args = command.split()
        out = subprocess.run([str(build / "bin" / f"px4-{cmd}"), "--instance", str(self.first + k), *args],
                             capture_output=True, text=True, timeout=10)
        return out.stdout + out.stderr

    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def alive(self) -> list[bool]:
        return [p.poll() is None for p in self.procs]

    def stop(self, grace: float = 3.0) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + grace
        for p in self.procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def __enter__(self) -> "SihSwarm":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

