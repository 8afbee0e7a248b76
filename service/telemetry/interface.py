"""The interface between the service and its recorders: :class:`Recorder`, :func:`session_info`, :class:`Recorders`.

The service calls, for every session, from whichever thread serves it:

* ``session_opened(sid, info)`` once, with ``info = session_info(...)``;
* ``step(sid, request, reply, t, seq, result)`` once per step request that
  the session answered by applying it (``result`` is the evaluator's
  :class:`~aerorom_service.online.evaluator.StepResult`) or by refusing it
  (``result=None``; ``reply`` is then the error reply). ``request`` and
  ``reply`` are the wire bytes verbatim. Replies re-sent from the reply cache
  (a retry of the same seq) are not steps: they change nothing;
* ``event(sid, kind, detail)`` for ``close`` (``reason``, ``message``,
  ``steps``), ``reset`` (``next_seq``) and ``error`` (``code``, ``message``,
  ``seq``: a failure that is not a step, e.g. an undecodable request);
  ``out_of_box`` events are derived by the recorders from the steps' masks;
* ``close()`` once at shutdown, after the last session closed.

Calls of one session must come in order (the service holds the session's
lock around ``handle_step``). Every call returns quickly: recorders queue
the work for a thread of their own; what they do when that queue is full is
their documented policy (the MCAP recorder blocks and never loses a step,
the Rerun stream skips steps and counts them). A recorder keeps references
to ``result``'s arrays: the caller must not modify them afterwards (the
evaluator allocates fresh ones for every step).
"""

from __future__ import annotations

import logging
from typing import Any, Iterable, Mapping, Protocol, runtime_checkable

import numpy as np
from aerorom_client.options import significant

from . import channels as C

__all__ = ["Recorder", "StepResultLike", "session_info", "Recorders", "make_recorders", "EVENT_KINDS"]

log = logging.getLogger("aerorom.telemetry")

#: the kinds of ``Recorder.event`` (``open`` is ``session_opened``; ``out_of_box`` is derived from steps)
EVENT_KINDS = ("open", "close", "reset", "error", "out_of_box")


class StepResultLike(Protocol):
    """What a recorder reads of a step result (the fields of the evaluator's ``StepResult``)."""

    n: int
    outputs: np.ndarray
    y_conv: np.ndarray
    y_lin: np.ndarray
    fc: np.ndarray
    y_corr: np.ndarray
    q0: np.ndarray
    weights: np.ndarray
    out_of_box: int
    fc_variance: np.ndarray | None


@runtime_checkable
class Recorder(Protocol):
    """A sink of the service's sessions, steps and events (see the module docstring)."""

    def session_opened(self, sid: str, info: Mapping[str, Any]) -> None: ...

    def step(self, sid: str, request: bytes, reply: bytes, t: float, seq: int,
             result: StepResultLike | None) -> None: ...

    def event(self, sid: str, kind: str, detail: Mapping[str, Any]) -> None: ...

    def close(self) -> None: ...


def session_info(rom, rom_id: str, options: Mapping[str, Any], *, client: str | None = None,
                 instance: str | None = None, source: str | None = None) -> dict[str, Any]:
    """The ``info`` of ``Recorder.session_opened``: what replay needs to re-run the session.

    ``rom`` is the session's :class:`~aerorom_service.rom.model.ReducedOrderModel`
    (kept under ``"rom"`` for the recorders: the MCAP log embeds its file, the
    Rerun stream plots its surfaces); every other entry is plain data.
    """
    machs = [float(m) for m in rom.step_machs] if rom.conditions else []
    # every option that makes the session differ from the defaults (aerorom_client.options.significant: sessions
    # that use none of the later options log what they logged before); replay rebuilds the rest from the defaults
    opts = significant(options)
    return {
        "rom": rom,
        "rom_id": str(rom_id),
        "rom_name": rom.name,
        "content_hash": rom.content_hash,
        "source": source,
        "options": opts,
        "conditions": list(rom.conditions),
        "modes": list(rom.modes),
        "outputs": list(rom.outputs),
        "dt": float(rom.dt),
        "step_machs": machs,
        "client": client,
        "instance": instance,
    }


def plain_info(info: Mapping[str, Any]) -> dict[str, Any]:
    """``info`` without the ROM object: what goes into a log."""
    return {k: v for k, v in info.items() if k != "rom"}


class Recorders:
    """Several recorders behind one :class:`Recorder` (e.g. MCAP and Rerun); calls go to each in turn.

    A recorder that raises is logged and the others still get the call, so
    one failing sink cannot stop the service's step path.
    """

    def __init__(self, recorders: Iterable[Recorder]):
        self.recorders = [r for r in recorders if r is not None]

    def _each(self, name: str, *args) -> None:
        for r in self.recorders:
            try:
                getattr(r, name)(*args)
            except Exception:
                log.exception("recorder %s: %s failed", type(r).__name__, name)

    def session_opened(self, sid: str, info: Mapping[str, Any]) -> None:
        self._each("session_opened", sid, info)

    def step(self, sid: str, request: bytes, reply: bytes, t: float, seq: int, result) -> None:
        for r in self.recorders:
            try:
                r.step(sid, request, reply, t, seq, result)
            except Exception:
                log.exception("recorder %s: step failed", type(r).__name__)

    def event(self, sid: str, kind: str, detail: Mapping[str, Any]) -> None:
        self._each("event", sid, kind, detail)

    def close(self) -> None:
        self._each("close")

    def __len__(self) -> int:
        return len(self.recorders)


def make_recorders(*, record: str | None = None, rerun: Iterable[str] = (), encoding: str = C.DEFAULT_ENCODING,
                   max_bytes: int = 0, max_seconds: float = 0.0,
                   service: Mapping[str, Any] | None = None) -> Recorders | None:
    """The recorders ``aerorom serve`` asks for: MCAP logs under ``record``, a Rerun stream to ``rerun`` targets.

    None when neither is asked for (the service then skips the calls).
    ``service``: version, instance and configuration for the log's metadata.
    """
    out: list[Recorder] = []
    if record:
        from .mcap_recorder import McapRecorder

        out.append(McapRecorder(record, service=service, encoding=encoding, max_bytes=max_bytes,
                                max_seconds=max_seconds))
    targets = list(rerun or ())
    if targets:
        from .rerun_stream import RerunStreamer

        out.append(RerunStreamer(targets))
    return Recorders(out) if out else None
