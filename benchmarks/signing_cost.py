"""The CPU cost of MAVLink 2 signing in the simulator's hot paths (docs/mavlink.md, Signing):
one SET_POSITION_TARGET_LOCAL_NED datagram received by a sim_bridge Link, unsigned (the fast path,
no pymavlink) and signed (pymavlink decode + signature check), and one telemetry frame signed
after the fast encoder (``offboard.signing.sign_frame``). Prints microseconds per datagram/frame.

    python benchmarks/signing_cost.py [--n 20000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from offboard import signing  # noqa: E402
from offboard.mavlink.signing import setup_signing  # noqa: E402
from sim_bridge.links import CRC_EXTRA, Link  # noqa: E402

KEY = bytes(range(32))


class Sink:
    """A dispatcher that only counts (the cost measured is the link's, not the vehicle's)."""

    def __init__(self):
        self.n = 0

    def handle_setpoint(self, *a):
        self.n += 1

    def handle(self, link, m):
        self.n += 1


def frames(n: int, key: bytes | None) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    if key is not None:
        setup_signing(mav, key)
    return [mav.set_position_target_local_ned_encode(i, 1, 1, 1, 3527, 0, 0, 0, 0.5, 0.1, -0.2, 0, 0, 0, 0, 0)
            .pack(mav) for i in range(n)]


def per_call_us(fn, items) -> float:
    t0 = time.perf_counter()
    for x in items:
        fn(x)
    return 1e6 * (time.perf_counter() - t0) / len(items)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=20000)
    a = p.parse_args()
    addr = ("127.0.0.1", 40000)
    for label, key in (("unsigned, fast path", None), ("signed, pymavlink decode + verify", KEY)):
        sink = Sink()
        link = Link(sink, 0, 0, addr, Counter(), signing_key=key)
        data = frames(a.n, key)
        us = per_call_us(lambda d: link.datagram_received(d, addr), data)
        assert sink.n == a.n, (label, sink.n, link.counters)
        print(f"setpoint datagram received, {label}: {us:.2f} us")
    tele = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    plain = [tele.attitude_encode(i, 0.1, -0.2, 3.0, 0.0, 0.0, 0.0).pack(tele) for i in range(a.n)]
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    setup_signing(mav, KEY)
    ce = CRC_EXTRA[mavlink2.MAVLINK_MSG_ID_ATTITUDE]
    us = per_call_us(lambda f: signing.sign_frame(f, mav.signing, ce), plain)
    print(f"telemetry frame signed after the fast encoder (sign_frame): {us:.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
