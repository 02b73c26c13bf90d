"""The bus's event queue (``_base._EventQueue``, asyncio.Queue's put/get without its task
accounting): order, waiting consumers, and a cancelled consumer never swallowing an item."""

from __future__ import annotations

import asyncio

import pytest

from flockctl.transport._base import _EventQueue


async def test_first_in_first_out_and_empty():
    q = _EventQueue()
    assert q.empty() and q.qsize() == 0
    with pytest.raises(asyncio.QueueEmpty):
        q.get_nowait()
    for i in range(5):
        q.put_nowait(i)
    assert q.qsize() == 5 and not q.empty()
    assert [q.get_nowait() for _ in range(3)] == [0, 1, 2]
    assert await q.get() == 3 and await q.get() == 4 and q.empty()


async def test_waiting_consumers_are_served_in_order_one_item_each():
    q = _EventQueue()
    got: list[tuple[int, int]] = []

    async def consumer(k: int) -> None:
        got.append((k, await q.get()))

    tasks = [asyncio.create_task(consumer(k)) for k in range(3)]
    await asyncio.sleep(0)  # all three waiting
    for item in (10, 11, 12):
        q.put_nowait(item)
    await asyncio.wait_for(asyncio.gather(*tasks), 1.0)
    assert sorted(got) == [(0, 10), (1, 11), (2, 12)]


async def test_a_cancelled_consumer_passes_its_wake_up_on():
    """Woken by a put and cancelled before it ran: the item stays queued and the next waiting
    consumer gets it (asyncio.Queue's rule); a consumer cancelled while waiting leaves nothing."""
    q = _EventQueue()
    first = asyncio.create_task(q.get())
    second = asyncio.create_task(q.get())
    await asyncio.sleep(0)
    q.put_nowait("x")  # wakes `first` ...
    first.cancel()  # ... which is cancelled before it runs
    assert await asyncio.wait_for(second, 1.0) == "x"
    with pytest.raises(asyncio.CancelledError):
        await first
    assert q.empty()

    waiting = asyncio.create_task(q.get())
    await asyncio.sleep(0)
    waiting.cancel()
    with pytest.raises(asyncio.CancelledError):
        await waiting
    q.put_nowait("y")
    assert q.get_nowait() == "y" and q.empty()
    q.put_nowait("z")
    assert await asyncio.wait_for(q.get(), 1.0) == "z"
