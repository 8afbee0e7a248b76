"""The asyncio form of the client: ``await connect()`` -> :class:`AsyncService` -> :class:`AsyncSession`.

Steps are native asyncio: the request is published from the event loop and
the reply arrives through a subscriber callback handed to the loop with
``call_soon_threadsafe``; ``asyncio.wait_for`` gives timeouts, on which the
same ``seq`` is resent (the service answers from its reply cache). Control
operations (catalog, open, close, reset) run the synchronous client's calls
in a worker thread.

    async with await aio.connect("tcp/127.0.0.1:7447") as service:
        roms = await service.catalog()
        async with await service.open(roms[0]["id"]) as session:
            r = await session.step(t=0.0, q=[1.0, 0.0, 0.0], mach=8.0)
"""

from __future__ import annotations

import asyncio
import time
from typing import Iterable

import zenoh

from . import protocol as P
from .client import RunReply, Service, StepReply, _open_options, _SessionBase
from .client import connect as _connect_sync
from .errors import AeroromError, StepTimeout, error_from_reply

__all__ = ["connect", "AsyncService", "AsyncSession"]

_ENCODING = zenoh.Encoding(P.ENCODING)
_MAX_REPLY_BYTES = 64 << 20


class AsyncSession(_SessionBase):
    """An asyncio session: ``await step(...)``, ``await run(...)``, ``await reset()``, ``await close()``."""

    def __init__(self, aservice: "AsyncService", reply: dict, options: dict, timeout: float, retry_interval: float,
                 window: int = 32):
        super().__init__(aservice.sync, reply, options, timeout, retry_interval)
        self._aservice = aservice
        self._loop = asyncio.get_running_loop()
        self._queue: asyncio.Queue = asyncio.Queue()
        self.window = window
        z = aservice.sync.zenoh
        loop, queue = self._loop, self._queue

        def on_reply(sample: zenoh.Sample) -> None:
            loop.call_soon_threadsafe(queue.put_nowait, sample.payload.to_bytes())

        def on_alive(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                loop.call_soon_threadsafe(queue.put_nowait, None)

        self._sub = z.declare_subscriber(self.keys["out"], on_reply)
        self._pub = z.declare_publisher(self.keys["in"], encoding=_ENCODING,
                                        congestion_control=zenoh.CongestionControl.BLOCK, express=False)
        self._alive = z.liveliness().declare_subscriber(self.keys["alive"], on_alive)

    async def _next(self, deadline: float) -> dict | None:
        """The next message, or None at ``deadline`` (a retry is due)."""
        wait = deadline - time.monotonic()
        if wait <= 0:
            return None
        try:
            data = await asyncio.wait_for(self._queue.get(), wait)
        except asyncio.TimeoutError:
            return None
        if data is None:
            raise self._lost("gone", "the session's liveliness token vanished (instance stopped or session freed)")
        msg = P.decode(data, _MAX_REPLY_BYTES)
        if "event" in msg:
            raise self._lost(msg.get("reason", "closed"), msg.get("message", "closed by the service"))
        return msg

    async def step(self, t: float = 0.0, q=None, conditions=None, *, timeout: float | None = None, **named) -> StepReply:
        """As :meth:`aerorom_client.Session.step`, awaited."""
        if q is None:
            raise TypeError("step() needs q, the modal inputs")
        if self.closed:
            raise self._lost("closed", "closed")
        seq = self.next_seq
        payload = self._request(seq, t, q, conditions, named)
        end = time.monotonic() + (self.timeout if timeout is None else timeout)
        self._pub.put(payload)
        retry_at = time.monotonic() + self.retry_interval
        while True:
            msg = await self._next(min(end, retry_at))
            if msg is None:
                if time.monotonic() >= end:
                    raise StepTimeout(f"session {self.id}: no reply within the timeout (seq {seq})", session=self.id, seq=seq)
                self._pub.put(payload)
                retry_at = time.monotonic() + self.retry_interval
                continue
            rseq = msg.get("seq")
            if "error" in msg and (rseq is None or rseq == seq):
                raise error_from_reply(msg)
            if rseq == seq and "error" not in msg:
                self.next_seq = seq + 1
                return StepReply(msg, self.outputs, self.inputs)

    async def run(self, inputs, *, window: int | None = None, timeout: float | None = None) -> RunReply:
        """As :meth:`aerorom_client.Session.run`, awaited (pipelined, ``window`` requests in flight)."""
        payloads = self._table(inputs)
        N = len(payloads)
        W = max(1, window or self.window)
        per_step = self.timeout if timeout is None else timeout
        base = self.next_seq
        results: list = [None] * N
        sent = done = 0
        end = time.monotonic() + per_step
        retry_at = time.monotonic() + self.retry_interval
        while done < N:
            while sent < N and sent - done < W:
                self._pub.put(payloads[sent])
                sent += 1
            msg = await self._next(min(end, retry_at))
            if msg is None:
                if time.monotonic() >= end:
                    self.next_seq = base + done
                    raise StepTimeout(f"session {self.id}: no reply for seq {base + done} within the timeout",
                                      session=self.id, seq=base + done, completed=done)
                for i in range(done, sent):
                    self._pub.put(payloads[i])
                retry_at = time.monotonic() + self.retry_interval
                continue
            i = msg.get("seq", 0) - base
            if "error" in msg:
                if msg.get("seq") is None or i == done:
                    self.next_seq = base + done
                    await self._drain(base + sent - 1)
                    err = error_from_reply(msg)
                    err.details["completed"] = done
                    raise err
                continue
            if 0 <= i < N and results[i] is None:
                results[i] = msg
                while done < N and results[done] is not None:
                    done += 1
                end = time.monotonic() + per_step
                retry_at = time.monotonic() + self.retry_interval
        self.next_seq = base + N
        return RunReply(results, self.outputs)

    async def _drain(self, last_seq: int) -> None:
        """Swallow the replies still in flight after an error (follow-on seq_gap errors), briefly."""
        end = time.monotonic() + min(1.0, self.timeout)
        while True:
            msg = await self._next(end)
            if msg is None or msg.get("seq", 0) >= last_seq:
                return

    async def reset(self) -> None:
        await asyncio.to_thread(self.service._ctl, self.instance, "reset", P.session_request(self.id))
        self.next_seq = 1

    async def close(self) -> None:
        if getattr(self, "_released", False):
            return
        self._released = True
        was_closed, self.closed = self.closed, True
        if not was_closed:
            try:
                await asyncio.to_thread(self.service._ctl, self.instance, "close", P.session_request(self.id),
                                        min(self.timeout, 5.0))
            except AeroromError:
                pass
        for h in (self._alive, self._pub, self._sub):
            try:
                h.undeclare()
            except zenoh.ZError:
                pass

    async def __aenter__(self) -> "AsyncSession":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


class AsyncService:
    """The asyncio face of :class:`aerorom_client.Service` (which it wraps as ``sync``)."""

    def __init__(self, sync: Service):
        self.sync = sync
        self._sessions: set[AsyncSession] = set()

    async def catalog(self, timeout: float | None = None) -> list[dict]:
        return await asyncio.to_thread(self.sync.catalog, timeout)

    async def open(self, rom: str, *, variant: str = "corrected", blend: str = "1", out_of_box: str = "clamp",
                   fc_variance: bool = False, convolution: str = "exact", realization_tol: float | None = None,
                   realization_max_order: int | None = None, fc_scheme: str | None = None, instance: str | None = None,
                   timeout: float | None = None, retry_interval: float = 1.0, window: int = 32) -> AsyncSession:
        """As :meth:`aerorom_client.Service.open` (same options), awaited."""
        options = _open_options(variant, blend, out_of_box, fc_variance, convolution, realization_tol,
                                realization_max_order, fc_scheme)
        t = self.sync.timeout if timeout is None else timeout
        reply = await asyncio.to_thread(self.sync._open, rom, options, instance, t)
        s = AsyncSession(self, reply, options, t, retry_interval, window)
        self._sessions.add(s)
        return s

    async def close(self) -> None:
        for s in list(self._sessions):
            await s.close()
        await asyncio.to_thread(self.sync.close)

    async def __aenter__(self) -> "AsyncService":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


async def connect(endpoint: str | Iterable[str] | None = P.DEFAULT_ENDPOINT, **kwargs) -> AsyncService:
    """As :func:`aerorom_client.connect` (same keywords), awaited."""
    return AsyncService(await asyncio.to_thread(_connect_sync, endpoint, **kwargs))
