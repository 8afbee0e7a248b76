"""Reading an aerorom MCAP log back: sessions, their exchanges and events, metadata, embedded ROMs.

:func:`read_log` reads one file, or the files of a rotated log in order,
sequentially (``mcap.stream_reader.StreamReader``), so it also reads a log
cut short by a crash: every complete record up to the cut is kept and
``Log.truncated`` says so. It decodes both encodings (``msgpack``, ``json``)
into the same Python values, so json and msgpack logs replay the same.

:func:`iter_records` is the raw layer (used by ``recover``): the complete
MCAP records of a file, stopping cleanly where a truncated file ends.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from . import channels as C

__all__ = ["read_log", "Log", "LoggedSession", "Exchange", "LogError", "iter_records", "log_files"]


class LogError(ValueError):
    """A file that is not an aerorom MCAP log, or a log that cannot be used as asked."""


class _StrictReader:
    """A binary file whose short reads raise ``EndOfFile``: a truncated record never parses as a shorter one."""

    def __init__(self, f):
        self._f = f

    def read(self, n: int = -1) -> bytes:
        from mcap.exceptions import EndOfFile

        data = self._f.read(n)
        if n is not None and n > 0 and len(data) < n:
            raise EndOfFile()
        return data


def iter_records(path: str | Path, status: dict | None = None) -> Iterator[Any]:
    """The complete records of an MCAP file, in file order (chunks broken up, CRCs checked).

    Stops at the end of the file or at the first incomplete record; then
    ``status["truncated"]`` is True and ``status["reason"]`` says why.
    """
    from mcap.exceptions import EndOfFile, InvalidMagic, McapError
    from mcap.records import Footer
    from mcap.stream_reader import StreamReader

    st = status if status is not None else {}
    st.update(truncated=False, reason="", footer=False)
    with open(path, "rb") as f:
        reader = StreamReader(_StrictReader(f), validate_crcs=True)
        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except InvalidMagic as e:
                if st.get("footer") or _first_record_seen(st):
                    st.update(truncated=True, reason=f"bad trailing magic ({e})")
                    return
                raise LogError(f"{path}: not an MCAP file ({e})") from None
            except EndOfFile:
                st.update(truncated=True, reason="the file ends inside a record (cut short, e.g. by a crash)")
                return
            except (McapError, ValueError, OSError, EOFError, IndexError, KeyError, UnicodeDecodeError) as e:
                st.update(truncated=True, reason=f"unreadable record at the end ({type(e).__name__}: {e})")
                return
            except Exception as e:  # zstandard/lz4 errors on a partial chunk, struct.error
                st.update(truncated=True, reason=f"unreadable record at the end ({type(e).__name__}: {e})")
                return
            st["records"] = st.get("records", 0) + 1
            if isinstance(rec, Footer):
                st["footer"] = True
            yield rec


def _first_record_seen(st: dict) -> bool:
    return st.get("records", 0) > 0


@dataclass
class Exchange:
    """One step request of a session and what answered it."""

    k: int  # the session's exchange counter (MCAP sequence)
    log_time: int  # nanoseconds (UNIX epoch) at the recorder
    request: dict
    reply: dict | None = None  # the step reply of an applied step
    error: dict | None = None  # the error reply of a refused request
    corrections: dict | None = None
    request_bytes: bytes = b""
    reply_bytes: bytes = b""

    @property
    def applied(self) -> bool:
        return self.reply is not None

    @property
    def seq(self) -> int:
        return self.request.get("seq", 0)

    @property
    def t(self) -> float:
        return self.request.get("t", 0.0)

    @property
    def conditions(self) -> list:
        return self.request.get("conditions", [])

    @property
    def q(self) -> list:
        return self.request.get("q", [])

    def step_result(self):
        """The recorded step as an evaluator ``StepResult`` (what the recorders consume)."""
        from ..online.evaluator import StepResult

        r, c = self.reply, self.corrections or {}
        if r is None:
            raise LogError(f"exchange {self.k} was refused ({(self.error or {}).get('error')}); it has no result")
        arr = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
        nan = np.full(len(r["outputs"]), np.nan)
        fv = c.get("fc_variance", r.get("fc_variance"))
        return StepResult(
            n=int(r["n"]), outputs=arr(r["outputs"]), y_conv=arr(r["y_conv"]), fc=arr(r["fc"]),
            y_lin=arr(c["y_lin"]) if "y_lin" in c else nan, y_corr=arr(c["y_corr"]) if "y_corr" in c else nan,
            q0=arr(c["q0"]) if "q0" in c else nan, weights=arr(r["weights"]), out_of_box=int(r["out_of_box"]),
            fc_variance=None if fv is None else arr(fv),
        )


@dataclass
class LoggedSession:
    sid: str
    info: dict  # the detail of its "open" event (ROM, options, names, dt)
    # ("exchange", Exchange) and ("event", event dict) in recorded order
    records: list = field(default_factory=list)
    exchanges: dict = field(default_factory=dict)  # k -> Exchange
    continued: bool = False  # the first file read began in the middle of this session
    closed: bool = False
    cut: int = 0  # incomplete exchanges at the end of a truncated log, left out

    @property
    def steps(self) -> list[Exchange]:
        return [x for kind, x in self.records if kind == "exchange" and x.applied]

    @property
    def outputs(self) -> list[str]:
        return list(self.info.get("outputs", []))


@dataclass
class Log:
    paths: list[Path]
    metadata: list[tuple[str, dict]] = field(default_factory=list)
    roms: dict[str, bytes] = field(default_factory=dict)  # content hash -> .arom bytes
    sessions: dict[str, LoggedSession] = field(default_factory=dict)
    # (kind, sid, payload) in file order across sessions: kind "open" | "exchange" | "event"
    timeline: list = field(default_factory=list)
    service_events: list[dict] = field(default_factory=list)
    encodings: set[str] = field(default_factory=set)
    truncated: bool = False  # the file read ends inside a record
    recovered: bool = False  # written by recover from a truncated log
    truncation: str = ""

    def rom(self, content_hash: str):
        """The embedded ROM with this content hash, loaded and checked (:class:`LogError` if absent)."""
        from ..rom.file import rom_from_bytes

        data = self.roms.get(content_hash)
        if data is None:
            raise LogError(f"the log embeds no ROM with content hash {content_hash} "
                           f"(embedded: {sorted(self.roms) or 'none'})")
        rom = rom_from_bytes(data, source=f"attachment {C.attachment_name(content_hash)}")
        if rom.content_hash != content_hash:
            raise LogError(f"attachment {C.attachment_name(content_hash)} holds a ROM with content hash "
                           f"{rom.content_hash}, not {content_hash}")
        return rom

    @property
    def info(self) -> dict:
        """The first ``aerorom`` metadata record."""
        for name, data in self.metadata:
            if name == C.METADATA_LOG:
                return data
        return {}


def log_files(paths: Iterable[str | Path]) -> list[Path]:
    """Files named, with folders expanded to their ``*.mcap`` files (sorted)."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise LogError(f"no .mcap files in folder {p}")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise LogError(f"log {p} does not exist")
    if not out:
        raise LogError("no log given")
    return out


def read_log(paths: str | Path | Iterable[str | Path]) -> Log:
    """Read a log (one file, several files of a rotated log in order, or a folder of them)."""
    from mcap.records import Attachment, Channel, Message, Metadata

    if isinstance(paths, (str, Path)):
        paths = [paths]
    files = log_files(paths)
    log = Log(paths=files)
    for path in files:
        channels: dict[int, tuple[str | None, str, Any]] = {}
        status: dict = {}
        for rec in iter_records(path, status):
            if isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    continue
                sid, kind, dec = ch
                try:
                    value = dec(rec.data)
                except Exception as e:
                    raise LogError(f"{path}: message on {C.session_topic(sid or '-', kind)} cannot be decoded ({e})") from None
                _add_message(log, path, sid, kind, value, rec)
            elif isinstance(rec, Channel):
                parsed = C.parse_topic(rec.topic)
                if parsed is None:
                    continue
                log.encodings.add(rec.message_encoding)
                channels[rec.id] = (*parsed, C.decoder(rec.message_encoding))
            elif isinstance(rec, Attachment):
                if rec.media_type == C.ROM_MEDIA_TYPE or rec.name.endswith(".arom"):
                    h = "sha256:" + rec.name.rsplit("/", 1)[-1].removesuffix(".arom")
                    log.roms.setdefault(h, rec.data)
            elif isinstance(rec, Metadata):
                log.metadata.append((rec.name, dict(rec.metadata)))
        if status.get("truncated"):
            log.truncated = True
            log.truncation = f"{path}: {status['reason']}"
    if not any(name == C.METADATA_LOG for name, _ in log.metadata):
        raise LogError(f"{', '.join(map(str, files))}: not an aerorom log (no '{C.METADATA_LOG}' metadata record)")
    for name, data in log.metadata:
        if name == "aerorom.recovered" and data.get("truncated") == "true":
            log.recovered = True
            log.truncation = log.truncation or f"recovered from a truncated log ({data.get('reason', '')})"
    if log.truncated or log.recovered:
        _drop_cut_exchanges(log)
    return log


def _complete(x: Exchange) -> bool:
    return x.error is not None or (x.reply is not None and x.corrections is not None)


def _drop_cut_exchanges(log: Log) -> None:
    """A crash can cut the last step of a session between its messages: such a step was not recorded."""
    cut = set()
    for s in log.sessions.values():
        while s.records and s.records[-1][0] == "exchange" and not _complete(s.records[-1][1]):
            _, x = s.records.pop()
            s.exchanges.pop(x.k, None)
            s.cut += 1
            cut.add(id(x))
    if cut:
        log.timeline = [r for r in log.timeline if not (r[0] == "exchange" and id(r[2]) in cut)]


def _add_message(log: Log, path: Path, sid: str | None, kind: str, value: Any, rec) -> None:
    if sid is None:
        log.service_events.append(value)
        return
    s = log.sessions.get(sid)
    if kind == "events":
        ev = value
        if ev.get("kind") == "open":
            detail = ev.get("detail", {})
            if s is None:
                s = log.sessions[sid] = LoggedSession(sid, detail, continued=bool(detail.get("continued")))
                log.timeline.append(("open", sid, detail))
            return  # a rotated file's repeat of an open session
        if s is None:
            s = log.sessions[sid] = LoggedSession(sid, {}, continued=True)
        s.records.append(("event", ev))
        log.timeline.append(("event", sid, ev))
        if ev.get("kind") == "close":
            s.closed = True
        return
    if s is None:
        s = log.sessions[sid] = LoggedSession(sid, {}, continued=True)
    k = rec.sequence
    if kind == "inputs":
        x = Exchange(k=k, log_time=rec.log_time, request=value if isinstance(value, dict) else {},
                     request_bytes=rec.data)
        s.exchanges[k] = x
        s.records.append(("exchange", x))
        log.timeline.append(("exchange", sid, x))
        return
    x = s.exchanges.get(k)
    if x is None:
        return  # its request was in a file not given
    if kind == "outputs":
        x.reply, x.reply_bytes = value, rec.data
    elif kind == "errors":
        x.error, x.reply_bytes = value, rec.data
    elif kind == "corrections":
        x.corrections = value
