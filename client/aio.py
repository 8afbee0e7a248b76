"""The asyncio form of the client: ``await connect()`` -> :class:`AsyncService` -> :class:`AsyncSession`.

Steps are native asyncio: the request is published from the event loop and
the replies are read off the subscriber's channel by a daemon thread per
session, which hands the messages it accepts (see ``aerorom_client.client``:
exactly the session's key, decodable, this session's) to the loop with
``call_soon_threadsafe``; ``asyncio.wait_for`` gives timeouts, on which the
same ``seq`` is resent (the service answers from its reply cache). The
session's liveliness is watched by the synchronous client's watchdog. No
thread here keeps the process alive: the readers are daemons, stopped by
``close()`` or at interpreter exit. Control operations (catalog, open,
close, reset) run the synchronous client's calls in a worker thread.

    async with await aio.connect("tcp/127.0.0.1:7447") as service:
        roms = await service.catalog()
        async with await service.open(roms[0]["id"]) as session:
            r = await session.step(t=0.0, q=[1.0, 0.0, 0.0], mach=8.0)
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Iterable

import zenoh

from . import protocol as P
from .client import _WAKE_LEN, RunReply, Service, StepReply, _Inbox, _open_options, _open_signature, _SessionBase
from .client import connect as _connect_sync
from .errors import AeroromError, StepTimeout, error_from_reply

__all__ = ["connect", "AsyncService", "AsyncSession"]

_ENCODING = zenoh.Encoding(P.ENCODING)
_LOST = None  # what the reader hands the loop when the session's liveliness token is gone


class AsyncSession(_SessionBase):
    """An asyncio session: ``await step(...)``, ``await run(...)``, ``await reset()``, ``await close()``."""

    def __init__(self, aservice: "AsyncService", reply: dict, options: dict, timeout: float, retry_interval: float,
                 window: int = 32):
        super().__init__(aservice.sync, reply, options, timeout, retry_interval)
        self._aservice = aservice
        self._loop = asyncio.get_running_loop()
        self._queue: asyncio.Queue = asyncio.Queue()
        self.window = window
        sync = aservice.sync
        z = sync.zenoh
        self._sub = z.declare_subscriber(self._out_key, zenoh.handlers.RingChannel(max(1024, 4 * window)))
        self._pub = z.declare_publisher(self.keys["in"], encoding=_ENCODING,
                                        congestion_control=zenoh.CongestionControl.BLOCK, express=False)
        self._alive = z.liveliness().declare_subscriber(self.keys["alive"], zenoh.handlers.RingChannel(8))
        self._box = _Inbox(self._out_key, sync._wake, self._alive)
        sync._watchdog.add(self._box)
        self._reader = threading.Thread(target=self._read, name=f"aerorom-aio-reader-{self.id}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        """The reader thread: accepted messages (and the lost marker) from the subscriber to the loop's queue."""
        recv, accept, key = self._sub.recv, self._accept, self._out_key
        wake = self._box.wake
        call, put = self._loop.call_soon_threadsafe, self._queue.put_nowait
        while True:
            try:
                sample = recv()
            except Exception:  # noqa: BLE001 - the Zenoh session closed
                return
            data = sample.payload.to_bytes()
            if data[:_WAKE_LEN] == wake:
                tail = data[_WAKE_LEN:]
                if tail == b"X":
                    return  # close() or the interpreter's exit
                if tail != b"L":
                    continue
                item = _LOST
            else:
                item = accept(str(sample.key_expr), data, key)
                if item is None:
                    continue
            try:
                call(put, item)
            except RuntimeError:  # the event loop is closed
                return

    async def _next(self, deadline: float) -> dict | None:
        """The next message, or None at ``deadline`` (a retry is due)."""
        wait = deadline - time.monotonic()
        if wait <= 0:
            return None
        try:
            msg = await asyncio.wait_for(self._queue.get(), wait)
        except asyncio.TimeoutError:
            return None
        if msg is _LOST:
            raise self._lost("gone", "the session's liveliness token vanished (instance stopped or session freed)")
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
        copies = 1
        retry_at = time.monotonic() + self.retry_interval
        while True:
            msg = await self._next(min(end, retry_at))
            if msg is None:
                if time.monotonic() >= end:
                    raise StepTimeout(f"session {self.id}: no reply within the timeout (seq {seq})", session=self.id, seq=seq)
                self._pub.put(payload)
                copies += 1
                retry_at = time.monotonic() + self.retry_interval
                continue
            if self._leftover is not None and self._is_leftover(msg):
                continue
            rseq = msg.get("seq")
            if "error" in msg:
                if rseq == seq:
                    self._refused(seq, copies - 1)
                    raise error_from_reply(msg)
                if rseq is None:  # for this session but for no step: the service's word on this very step decides
                    answer = await asyncio.to_thread(self._confirm, seq, payload, end)
                    if answer is not None and "error" in answer:
                        self._refused(seq, copies)
                        raise error_from_reply(answer)
                    self._drop("no_seq_error")
                    if answer is None:
                        continue
                    self._settled(seq)
                    self.next_seq = seq + 1
                    return StepReply(answer, self.outputs, self.inputs)
                self._drop("unexpected_seq")
                continue
            if rseq == seq:
                self._settled(seq)
                self.next_seq = seq + 1
                return StepReply(msg, self.outputs, self.inputs)
            self._drop("unexpected_seq")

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
        rounds, sent_in = 0, [0] * N  # resend rounds so far; the round request i was first sent in
        while done < N:
            while sent < N and sent - done < W:
                self._pub.put(payloads[sent])
                sent_in[sent] = rounds
                sent += 1
            msg = await self._next(min(end, retry_at))
            if msg is None:
                if time.monotonic() >= end:
                    self.next_seq = base + done
                    raise StepTimeout(f"session {self.id}: no reply for seq {base + done} within the timeout",
                                      session=self.id, seq=base + done, completed=done)
                for i in range(done, sent):
                    self._pub.put(payloads[i])
                rounds += 1
                retry_at = time.monotonic() + self.retry_interval
                continue
            if self._leftover is not None and self._is_leftover(msg):
                continue
            rseq = msg.get("seq")
            via_query = False
            if rseq is None and "error" in msg:  # for this session but for no step: ask about the first one pending
                answer = await asyncio.to_thread(self._confirm, base + done, payloads[done], end)
                if answer is None or "error" not in answer:
                    self._drop("no_seq_error")
                if answer is None:
                    continue
                msg, rseq, via_query = answer, answer.get("seq"), True
            i = -1 if rseq is None else rseq - base
            if "error" in msg:
                if rseq is None or i == done:
                    self.next_seq = base + done
                    if done:
                        self._settled(base + done - 1)
                    self._refused(base + done, 1 + rounds - sent_in[done] - (0 if via_query else 1))
                    await self._drain(base + sent - 1)
                    err = error_from_reply(msg)
                    err.details["completed"] = done
                    raise err
                self._drop("unexpected_seq")
                continue
            if 0 <= i < sent and results[i] is None:
                results[i] = msg
                while done < N and results[done] is not None:
                    done += 1
                end = time.monotonic() + per_step
                retry_at = time.monotonic() + self.retry_interval
            else:
                self._drop("unexpected_seq")
        self.next_seq = base + N
        if N:
            self._settled(base + N - 1)
        return RunReply(results, self.outputs)

    async def _drain(self, last_seq: int) -> None:
        """Swallow the replies still in flight after an error (follow-on seq_gap errors), briefly."""
        end = time.monotonic() + min(1.0, self.timeout)
        while True:
            msg = await self._next(end)
            if msg is None:
                return
            if self._leftover is not None:
                self._is_leftover(msg)  # a retry's refusal of the refused step: one less to come
            rseq = msg.get("seq")
            if type(rseq) is int and rseq >= last_seq:
                return

    async def reset(self) -> None:
        await asyncio.to_thread(self.service._ctl, self.instance, "reset", P.session_request(self.id))
        self.next_seq = 1

    async def close(self) -> None:
        if getattr(self, "_released", False):
            return
        await asyncio.to_thread(self._close_blocking)

    def _close_blocking(self) -> None:
        if getattr(self, "_released", False):
            return
        self._released = True
        was_closed, self.closed = self.closed, True
        self.service._watchdog.discard(self._box)
        if not was_closed:
            try:
                self.service._ctl(self.instance, "close", P.session_request(self.id), min(self.timeout, 5.0))
            except AeroromError:
                pass
        self._release_local()

    def _release_local(self, wait: float = 1.0) -> None:
        self._released = True
        self.service._watchdog.discard(self._box)
        if self._reader.is_alive() and self._reader is not threading.current_thread():
            self._interrupt()
            self._reader.join(timeout=wait)
        handles = [self._alive, self._pub]
        if not self._reader.is_alive():  # never undeclare a subscriber a thread is blocked on (pyo3 refuses)
            handles.append(self._sub)
        for h in handles:
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.service._sessions.discard(self)
        self._aservice._sessions.discard(self)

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

    async def open(self, rom: str, *, instance: str | None = None, timeout: float | None = None,
                   retry_interval: float = 1.0, window: int = 32, resume: str | None = None,
                   **options) -> AsyncSession:
        """As :meth:`aerorom_client.Service.open` (the same session options and ``resume``), awaited.

        No ``rpc``: an asyncio session's steps are published (the query form is the sync client's)."""
        options = _open_options(**options)
        t = self.sync.timeout if timeout is None else timeout
        reply = await asyncio.to_thread(self.sync._open, rom, options, instance, t, resume)
        s = AsyncSession(self, reply, options, t, retry_interval, window)
        self._sessions.add(s)
        self.sync._sessions.add(s)  # closed with the sync Service too (and at interpreter exit)
        return s

    open = _open_signature(open)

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
