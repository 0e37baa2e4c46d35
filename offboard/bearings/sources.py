"""Asynchronous bearing sources. One protocol, ``BearingSource``:

    async with UdpBearingSource("127.0.0.1", 15540, observer_id=1) as src:
        async for frame in src:          # frame: list[BearingMeasurement], one per datagram
            book.ingest(frame, time.time(), attitude)

``start()`` binds/starts, ``close()`` stops and ends the iteration; ``__aiter__`` yields one list
of measurements per camera frame (possibly empty: the camera is alive but saw nothing). A slow
consumer never blocks the source: beyond ``queue_size`` frames the oldest is dropped and counted
(``stats["overflow"]``). Sources never raise on bad input; they count it in ``stats``.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from typing import AsyncIterator, Protocol, runtime_checkable

from ..core.measurement import BearingMeasurement
from ..core.bearing_wire import MAX_DATAGRAM, WireError, decode_frame

_CLOSED = object()


@runtime_checkable
class BearingSource(Protocol):
    async def start(self) -> None: ...

    async def close(self) -> None: ...

    def __aiter__(self) -> AsyncIterator[list[BearingMeasurement]]: ...


class FrameQueue:
    """Bounded frame queue shared by the sources: newest frames win, iteration ends on close."""

    def __init__(self, queue_size: int, stats: Counter):
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self._q: asyncio.Queue = asyncio.Queue(queue_size + 1)  # +1: room for the close marker
        self._size = queue_size
        self._stats = stats
        self._closed = False

    def put(self, frame: list[BearingMeasurement]) -> None:
        if self._closed:
            return
        while self._q.qsize() >= self._size:
            self._q.get_nowait()
            self._stats["overflow"] += 1
        self._q.put_nowait(frame)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._q.put_nowait(_CLOSED)

    async def __aiter__(self) -> AsyncIterator[list[BearingMeasurement]]:
        while True:
            frame = await self._q.get()
            if frame is _CLOSED:
                self._q.put_nowait(_CLOSED)  # a second iterator also ends
                return
            yield frame


class _WireProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: "UdpBearingSource"):
        self.owner = owner

    def datagram_received(self, data: bytes, addr) -> None:
        self.owner._datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.owner.stats["socket_errors"] += 1


class UdpBearingSource:
    """Wire-format datagrams (docs/bearings.md) on ``bind_host:port`` (port 0: any free port,
    read ``port`` after ``start``). ``observer_id``: keep only this observer's measurements
    (others are counted in ``stats["wrong_observer"]``); None keeps all.

    ``stats`` counters: datagrams, measurements, malformed, oversize, wrong_observer, overflow,
    socket_errors. ``last_error``: one line naming the sender and the bad field.
    """

    def __init__(self, bind_host: str = "127.0.0.1", port: int = 0, observer_id: int | None = None,
                 *, queue_size: int = 64):
        self.bind_host = bind_host
        self._port = int(port)
        self.observer_id = observer_id
        self.stats: Counter = Counter()
        self.last_error: str | None = None
        self._queue_size = queue_size
        self._queue: FrameQueue | None = None
        self._transport: asyncio.DatagramTransport | None = None

    @property
    def port(self) -> int:
        if self._transport is not None:
            return self._transport.get_extra_info("sockname")[1]
        return self._port

    async def start(self) -> None:
        if self._transport is not None:
            return
        self._queue = FrameQueue(self._queue_size, self.stats)
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _WireProtocol(self), local_addr=(self.bind_host, self._port))

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._queue is not None:
            self._queue.close()

    async def __aenter__(self) -> "UdpBearingSource":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    def __aiter__(self) -> AsyncIterator[list[BearingMeasurement]]:
        if self._queue is None:
            raise RuntimeError("UdpBearingSource: call start() before iterating")
        return self._queue.__aiter__()

    def _datagram(self, data: bytes, addr) -> None:
        self.stats["datagrams"] += 1
        if len(data) > MAX_DATAGRAM:
            self.stats["malformed"] += 1
            self.stats["oversize"] += 1
            self.last_error = f"{addr[0]}:{addr[1]}: datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}"
            return
        try:
            wf = decode_frame(data)
        except WireError as exc:
            self.stats["malformed"] += 1
            self.last_error = f"{addr[0]}:{addr[1]}: {exc}"
            return
        except Exception as exc:  # never let one datagram stop the feed
            self.stats["malformed"] += 1
            self.last_error = f"{addr[0]}:{addr[1]}: undecodable ({type(exc).__name__}: {exc})"
            return
        ms = wf.measurements
        if self.observer_id is not None and wf.vehicle != self.observer_id:
            # a frame for another vehicle: a mis-addressed camera; count its bearings (or the frame)
            self.stats["wrong_observer"] += max(len(ms), 1)
            self.last_error = (f"{addr[0]}:{addr[1]}: frame of vehicle {wf.vehicle} sent to the "
                               f"camera port of vehicle {self.observer_id}")
            return
        self.stats["measurements"] += len(ms)
        assert self._queue is not None
        self._queue.put(ms)
