"""Telemetry beside the service: every step to MCAP, live to the Rerun viewer, replayable (docs/telemetry.md).

One module per concept:

* :mod:`.interface`: the :class:`Recorder` protocol the service calls
  (``session_opened``, ``step``, ``event``, ``close``), :func:`session_info`
  and :class:`Recorders` (several recorders behind one);
* :mod:`.worker`: the bounded queue and writer thread that keep recorders
  off the step path;
* :mod:`.channels`: the log's layout (topics, schemas, encodings);
* :mod:`.mcap_recorder`: :class:`McapRecorder` (never loses a step; crash bound);
* :mod:`.rerun_stream`: :class:`RerunStreamer` (may thin out, counts what it skips);
* :mod:`.reader`: reading a log back (also a truncated one);
* :mod:`.replay`: ``--verify``, ``--csv``, ``--rerun``, ``--zenoh``;
* :mod:`.recover`: a truncated log to a valid one;
* :mod:`.cli`: the ``aerorom replay`` and ``aerorom recover`` commands.

Importing this package is cheap: mcap and rerun load only when a recorder is made.
"""

from .interface import EVENT_KINDS, Recorder, Recorders, session_info

__all__ = ["Recorder", "Recorders", "session_info", "EVENT_KINDS", "McapRecorder", "RerunStreamer"]


def __getattr__(name: str):
    if name == "McapRecorder":
        from .mcap_recorder import McapRecorder

        return McapRecorder
    if name == "RerunStreamer":
        from .rerun_stream import RerunStreamer

        return RerunStreamer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
