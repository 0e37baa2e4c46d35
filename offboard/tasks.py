"""asyncio structure shared by the link layer and the daemon."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


async def beside(sibling: Coroutine[Any, Any, Any], main: Callable[[asyncio.Task], Awaitable[T]], name: str) -> T:
    """``await main(task)`` while ``sibling`` runs as ``task``, a child of one TaskGroup; the
    sibling is cancelled when ``main`` ends, and an exception of ``main`` is raised as itself
    (not as an ExceptionGroup). ``main`` may look at the task (``done()``, ``result()``).
    The handshake's setpoint stream and the flight loop's sender watchdog run this way."""
    error: Exception | None = None
    async with asyncio.TaskGroup() as tg:
        task = tg.create_task(sibling, name=name)
        try:
            result = await main(task)
        except Exception as e:  # raised after the group, as itself
            error = e
        finally:
            task.cancel()
    if error is not None:
        raise error
    return result
