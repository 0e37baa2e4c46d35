"""offboard.demo.processes: child processes in their own groups, stopped with SIGTERM then SIGKILL, crashes
reported with their stderr tail. Real OS processes (python -c), no mocks."""

import asyncio
import os
import sys
import time

from offboard.demo.processes import Swarm, proc_cpu_seconds, tail


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0): check its state
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


async def test_stop_terminates_children_and_grandchildren(tmp_path):
    sw = Swarm(grace=2.0)
    # the child spawns a grandchild in its process group and prints its pid
    code = ("import subprocess, sys, time; "
            "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
            "print(p.pid, flush=True); time.sleep(60)")
    c = await sw.start("daemon 1", [sys.executable, "-c", code], tmp_path)
    for _ in range(100):
        if c.stdout_path.read_text().strip():
            break
        await asyncio.sleep(0.05)
    grandchild = int(c.stdout_path.read_text().split()[0])
    assert _alive(c.pid) and _alive(grandchild)
    await sw.stop()
    assert c.returncode is not None and c.returncode < 0      # killed by SIGTERM
    assert c.terminated_by_us and sw.failed() == []           # a stop is not a crash
    for _ in range(50):
        if not _alive(grandchild):
            break
        await asyncio.sleep(0.05)
    assert not _alive(grandchild)


async def test_sigterm_ignoring_child_is_killed_after_grace(tmp_path):
    sw = Swarm(grace=0.5)
    code = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); time.sleep(60)"
    c = await sw.start("stubborn", [sys.executable, "-c", code], tmp_path)
    for _ in range(100):
        if "up" in c.stdout_path.read_text():
            break
        await asyncio.sleep(0.05)
    t0 = time.monotonic()
    await sw.stop()
    assert c.returncode == -9
    assert time.monotonic() - t0 < 3.0


async def test_crash_is_reported_with_stderr_tail_and_json_summary(tmp_path):
    sw = Swarm()
    ok = await sw.start("good", [sys.executable, "-c", "print('{\"state\": \"done\", \"n\": 3}')"], tmp_path)
    bad = await sw.start("bad", [sys.executable, "-c", "import sys; sys.stderr.write('boom: bad config\\n'); sys.exit(3)"],
                         tmp_path)
    first = await asyncio.wait_for(sw.wait_first_failure(poll=0.05), 10)
    assert first is bad
    assert await sw.wait_all(10)
    assert sw.failed() == [bad]
    assert "boom: bad config" in bad.stderr_tail()
    assert bad.describe_exit() == "exit status 3"
    assert ok.last_json() == {"state": "done", "n": 3}
    assert bad.last_json() is None


def test_tail_and_cpu_helpers(tmp_path):
    p = tmp_path / "log"
    p.write_text("\n".join(f"line {k}" for k in range(100)))
    assert tail(p, 3) == "line 97\nline 98\nline 99"
    assert tail(tmp_path / "missing") == ""
    assert proc_cpu_seconds(os.getpid()) > 0
