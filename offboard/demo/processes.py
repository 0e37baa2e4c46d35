"""Child-process orchestration for a swarm of per-drone daemons (``offboard demo``; the flight tests use it too).

Every daemon runs as its own OS process in its own session (process group), so a terminal's
Ctrl-C reaches only the orchestrator, which then shuts the children down in a defined order:
SIGTERM to each group, wait up to ``grace`` seconds, then SIGKILL whatever is left. On Linux each
child also gets ``PR_SET_PDEATHSIG = SIGTERM``, so even a SIGKILLed orchestrator leaves no orphans.

stdout and stderr go to files (never pipes: a chatty child can't block on a full pipe), so the
tail of a crashed daemon's stderr can be shown and the full logs stay next to the demo's output.
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

_PR_SET_PDEATHSIG = 1


def _child_setup(nice: int = 0) -> None:  # runs in the child between fork and exec
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        except OSError:
            pass


def tail(path: Path, lines: int = 15, max_bytes: int = 8192) -> str:
    """The last ``lines`` lines of a text file ('' if it is missing)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            data = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return "\n".join(data.splitlines()[-lines:])


@dataclass
class Child:
    """One child process; ``name`` labels it in messages (e.g. ``daemon 3``)."""

    name: str
    argv: list[str]
    stdout_path: Path
    stderr_path: Path
    proc: asyncio.subprocess.Process | None = None
    started: float = 0.0
    ended: float | None = None
    terminated_by_us: bool = False
    cpu_s: float | None = None  # user+sys CPU seconds, last sample while it ran (proc_cpu_seconds)

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode

    def stderr_tail(self, lines: int = 15) -> str:
        return tail(self.stderr_path, lines)

    def last_json(self) -> dict | None:
        """The last stdout line that parses as a JSON object (the daemon's final summary)."""
        try:
            text = self.stdout_path.read_text("utf-8", "replace")
        except OSError:
            return None
        for line in reversed(text.splitlines()):
            line = line.strip()
            if line.startswith("{"):
                try:
                    obj = json.loads(line)
                except ValueError:
                    continue
                if isinstance(obj, dict):
                    return obj
        return None

    def describe_exit(self) -> str:
        rc = self.returncode
        if rc is None:
            return "running"
        if rc < 0:
            try:
                return f"killed by {signal.Signals(-rc).name}"
            except ValueError:
                return f"killed by signal {-rc}"
        return f"exit status {rc}"


@dataclass
class Swarm:
    """A set of children started together and always stopped together."""

    children: list[Child] = field(default_factory=list)
    grace: float = 5.0

    async def start(self, name: str, argv: list[str], log_dir: Path, env: dict | None = None,
                    nice: int = 0) -> Child:
        """Start ``argv`` in its own session; ``nice`` > 0 lowers its priority (e.g. so a
        real-time simulator in this process keeps the CPU while the children import)."""
        log_dir.mkdir(parents=True, exist_ok=True)
        stem = name.replace(" ", "-")
        child = Child(name, list(argv), log_dir / f"{stem}.stdout", log_dir / f"{stem}.stderr")
        with open(child.stdout_path, "wb") as out, open(child.stderr_path, "wb") as err:
            child.proc = await asyncio.create_subprocess_exec(
                *argv, stdin=asyncio.subprocess.DEVNULL, stdout=out, stderr=err,
                start_new_session=True, preexec_fn=lambda: _child_setup(nice), env=env)
        child.started = time.monotonic()
        self.children.append(child)
        return child

    def running(self) -> list[Child]:
        return [c for c in self.children if c.returncode is None]

    def failed(self) -> list[Child]:
        """Children that ended on their own with a non-zero status (crashes)."""
        return [c for c in self.children
                if c.returncode not in (None, 0) and not c.terminated_by_us]

    async def wait_all(self, timeout: float) -> bool:
        """Wait until every child has exited (True) or ``timeout`` passes (False)."""
        procs = [c.proc.wait() for c in self.running()]
        if not procs:
            return True
        try:
            await asyncio.wait_for(asyncio.gather(*procs), timeout)
        except asyncio.TimeoutError:
            return False
        finally:
            self._stamp()
        return True

    async def wait_first_failure(self, poll: float = 0.2) -> Child:
        """Return the first child that exits non-zero (runs until cancelled otherwise)."""
        while True:
            self._stamp()
            bad = self.failed()
            if bad:
                return bad[0]
            await asyncio.sleep(poll)

    def _stamp(self) -> None:
        now = time.monotonic()
        for c in self.children:
            if c.returncode is not None and c.ended is None:
                c.ended = now

    def _signal(self, child: Child, sig: int) -> None:
        if child.returncode is not None:
            return
        try:
            os.killpg(child.pid, sig)  # the child leads its own group: reaches its children too
        except ProcessLookupError:
            pass
        except PermissionError:
            child.proc.send_signal(sig)

    async def stop(self, grace: float | None = None) -> None:
        """SIGTERM every running child's group, wait up to ``grace`` s, then SIGKILL the rest."""
        grace = self.grace if grace is None else grace
        for c in self.running():
            c.terminated_by_us = True
            self._signal(c, signal.SIGTERM)
        if not await self.wait_all(grace):
            for c in self.running():
                self._signal(c, signal.SIGKILL)
            await self.wait_all(2.0)
        self._stamp()

    def stop_sync(self) -> None:
        """Last-resort synchronous kill (for ``atexit``/finally paths without a loop)."""
        for c in self.children:
            if c.proc is not None and c.proc.returncode is None:
                c.terminated_by_us = True
                try:
                    os.killpg(c.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass


def children_cpu_seconds() -> float:
    """User+system CPU seconds of all reaped children of this process so far."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def self_cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def proc_cpu_seconds(pid: int) -> float | None:
    """CPU seconds (user+sys) of a live process from /proc (Linux), None if unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime, stime (fields 14, 15)
