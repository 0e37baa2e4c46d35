"""MAVLink 2 signing of the daemon's link, from the drone config's ``vehicle.signing`` section.

``LinkSigning.from_config(cfg)`` loads the key file (0600, owned by us; offboard/signing.py) and the
timestamp store; ``apply(mav)`` switches pymavlink's signing on with the timestamp
max(clock, persisted + margin); ``save(mav)`` persists the current timestamp (every few seconds
from ``keep_saved`` and at close). New key: ``python -m offboard.mavlink.signing --new-key FILE``.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from dataclasses import dataclass
from pathlib import Path


from pymavlink.dialects.v20 import common as mavlink2

from ..signing import (REASONS, KeyFileError, TimestampStore, configure, load_key, rejections,  # noqa: F401
                       signing_timestamp, write_new_key)

SAVE_EVERY_S = 5.0


def message_ids(names) -> frozenset[int]:
    """Message ids of MAVLink message names (ValueError naming an unknown one)."""
    out = set()
    for n in names:
        mid = getattr(mavlink2, f"MAVLINK_MSG_ID_{n}", None)
        if mid is None:
            raise ValueError(f"unknown MAVLink message {n!r}")
        out.add(mid)
    return frozenset(out)


def setup_signing(mav, key: bytes, *, link_id: int = 0, accept_unsigned=(), timestamp: int | None = None) -> None:
    """MAVLink 2 signing on a pymavlink ``MAVLink`` object: sign outgoing, verify incoming."""
    configure(mav.signing, key, link_id, timestamp, message_ids(accept_unsigned))


@dataclass
class LinkSigning:
    """The signing of one link: key, link id and the persisted timestamp."""

    key: bytes
    link_id: int
    store: TimestampStore | None
    key_file: str = ""

    @classmethod
    def from_config(cls, sc) -> LinkSigning | None:
        """From a ``config.SigningConfig`` (paths already resolved); None when signing is off."""
        if sc is None or sc.key_file is None:
            return None
        ts = sc.timestamp_file or default_timestamp_file(sc.key_file)
        return cls(load_key(sc.key_file), sc.link_id, TimestampStore(ts), str(sc.key_file))

    def apply(self, mav) -> int:
        ts = self.store.initial() if self.store is not None else signing_timestamp()
        setup_signing(mav, self.key, link_id=self.link_id, timestamp=ts)
        self.save(mav)
        return ts

    def save(self, mav) -> None:
        if self.store is not None:
            self.store.save(mav.signing.timestamp)

    async def keep_saved(self, mav, period: float = SAVE_EVERY_S) -> None:
        """Save the timestamp every ``period`` seconds (run as a task; ``save`` again at stop)."""
        while True:
            await asyncio.sleep(period)
            try:
                self.save(mav)
            except OSError as exc:
                logging.getLogger(__name__).warning("cannot save the signing timestamp: %s", exc)


def default_timestamp_file(key_file: str | Path) -> str:
    """Beside the key: ``KEY.timestamp``."""
    return str(key_file) + ".timestamp"


def describe(mav) -> str:
    """``signing rejected: unsigned N, wrong_key N, replayed N, old N`` for logs and summaries."""
    r = rejections(mav.signing)
    return "signing rejected: " + ", ".join(f"{k} {r[k]}" for k in REASONS)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m offboard.mavlink.signing",
                                description="MAVLink 2 signing keys (docs/mavlink.md, Signing)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--new-key", metavar="FILE", help="write a fresh random 32-byte key (64 hex digits, mode 0600)")
    g.add_argument("--check", metavar="FILE", help="load a key file as the daemon does")
    a = p.parse_args(argv)
    try:
        if a.new_key:
            write_new_key(a.new_key)
            print(f"wrote {a.new_key} (mode 0600)")
        else:
            load_key(a.check)
            print(f"{a.check}: a valid 32-byte key")
    except FileExistsError:
        print(f"error: {a.new_key} exists; not overwriting a key", file=sys.stderr)
        return 2
    except (KeyFileError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
