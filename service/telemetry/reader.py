"""Reading an aerorom MCAP log back: sessions, their exchanges and events, metadata, embedded ROMs.

:func:`read_log` reads one file, or the files of a rotated log in order,
sequentially, so it also reads a log cut short by a crash: every complete
record up to the cut is kept and ``Log.truncated`` says so. It decodes both
encodings (``msgpack``, ``json``) and both layouts (``named``: topics
``/rom/<rom>/s<k>/...``, values keyed by name, the session id from the
channel's metadata; ``legacy``: ``/sessions/{sid}/...``, positional arrays)
into the same Python values (the legacy shapes: wire requests and replies,
corrections with arrays in the ROM's output order), so every log replays the
same.

A hostile or damaged file costs bounded time and memory and loses only what
is damaged. :func:`iter_records` (the raw layer, also used by ``recover``)
reads the file record by record with its own framing (not
``mcap.stream_reader``, whose chunk decompression trusts the declared
uncompressed size and is unbounded for lz4):

* no record is read past the end of the file (a declared length longer than
  what is left is a cut, or damage);
* a chunk that declares more than :data:`MAX_CHUNK_BYTES` uncompressed is
  refused before decompressing; otherwise it is decompressed with a bounded
  zstd/lz4 stream and refused as soon as it yields more than it declared;
  its CRC is checked; a chunk can hold only schema, channel and message
  records;
* a record that cannot be read is skipped by its length and reading goes on
  with the next one; when the framing itself is lost, the reader looks for
  the next chunk, attachment, metadata, data-end or footer record whose
  framing, compression and CRC check out and resumes there; only when none
  follows is the file truncated;
* every skipped record, and every message that cannot be decoded, is a
  :class:`BadRecord` (``Log.bad``, ``status["bad"]``) naming where it is,
  its channel and log time when known, and why.
"""

from __future__ import annotations

import io
import os
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from . import channels as C

__all__ = ["read_log", "Log", "LoggedSession", "Exchange", "LogError", "BadRecord", "FileState", "iter_records",
           "log_files", "MAX_CHUNK_BYTES", "format_log_time"]

#: the largest uncompressed chunk read (the recorder writes 64 KiB chunks, ``recover`` 1 MiB ones)
MAX_CHUNK_BYTES = 64 << 20
MAGIC = b"\x89MCAP0\r\n"

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_ATTACHMENT, _OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
_OP_STATISTICS, _OP_METADATA, _OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = 0x0B, 0x0C, 0x0D, 0x0E, 0x0F
_OP_NAMES = {_OP_HEADER: "header", _OP_FOOTER: "footer", _OP_SCHEMA: "schema", _OP_CHANNEL: "channel",
             _OP_MESSAGE: "message", _OP_CHUNK: "chunk", _OP_MESSAGE_INDEX: "message index",
             _OP_CHUNK_INDEX: "chunk index", _OP_ATTACHMENT: "attachment", _OP_ATTACHMENT_INDEX: "attachment index",
             _OP_STATISTICS: "statistics", _OP_METADATA: "metadata", _OP_METADATA_INDEX: "metadata index",
             _OP_SUMMARY_OFFSET: "summary offset", _OP_DATA_END: "data end"}
_COMPRESSIONS = ("", "zstd", "lz4")
# records the reader looks for to resume after lost framing
_RESYNC_OPS = np.array([0x02, 0x06, 0x09, 0x0C, 0x0F], dtype=np.uint8)
_WINDOW = 1 << 20


class LogError(ValueError):
    """A file that is not an aerorom MCAP log, or a log that cannot be used as asked."""


def format_log_time(ns: int | None) -> str:
    """``2025-01-31T12:00:00.123456789Z (1738324800123456789 ns)``: a log time readable and exact."""
    if ns is None:
        return "unknown"
    try:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ns // 1_000_000_000))
        return f"{stamp}.{ns % 1_000_000_000:09d}Z ({ns} ns)"
    except (OverflowError, OSError, ValueError):
        return f"{ns} ns"


def _size(n: int) -> str:
    for unit, k in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{n} B"


def _preview(data: bytes) -> str:
    data = bytes(data)
    head = data[:8].hex(" ")
    return f"{len(data)} byte(s)" + (f": {head}{' ...' if len(data) > 8 else ''}" if data else "")


def reason_of(e: BaseException) -> str:
    """An exception as a reason that is never empty."""
    text = str(e).strip()
    name = type(e).__name__
    if not text:
        text = {"FormatError": "an invalid or reserved msgpack type byte",
                "StackError": "nested too deep"}.get(name, "no detail given")
    return f"{name}: {text}"


@dataclass
class BadRecord:
    """Something in a log that could not be used: a message, a chunk, a record, or bytes with no framing."""

    path: Path
    kind: str  # "message", "chunk", "attachment", "record", "bytes"
    reason: str
    offset: int | None = None  # byte offset in the file (of the record, or of the chunk holding the message)
    size: int = 0  # bytes skipped (0: kept, e.g. an undecodable message recover copies verbatim)
    topic: str = ""
    log_time: int | None = None
    sequence: int | None = None
    count: int = 1  # messages this entry stands for
    last_log_time: int | None = None

    def __str__(self) -> str:
        where = f"{Path(self.path).name}"
        if self.offset is not None:
            where += f" byte {self.offset}"
        if self.kind == "message":
            what = f"message on {self.topic or '?'}"
            if self.count > 1:
                what = f"{self.count} messages on {self.topic or '?'}"
            what += f", log time {format_log_time(self.log_time)}"
            if self.count > 1 and self.last_log_time is not None:
                what += f" to {format_log_time(self.last_log_time)}"
            if self.sequence is not None and self.count == 1:
                what += f", sequence {self.sequence}"
        elif self.kind == "chunk":
            what = f"chunk of {self.size} bytes"
            if self.log_time or self.last_log_time:
                what += f" (messages declared from {format_log_time(self.log_time)} to " \
                        f"{format_log_time(self.last_log_time)})"
        elif self.kind == "bytes":
            what = f"{self.size} bytes with no readable record framing"
        else:
            what = f"{self.kind} record of {self.size} bytes"
        return f"{where}: {what}: {self.reason}"

    def as_dict(self) -> dict:
        return {"kind": self.kind, "offset": self.offset, "size": self.size, "topic": self.topic,
                "log_time": self.log_time, "sequence": self.sequence, "count": self.count, "reason": self.reason}


@dataclass
class FileState:
    """How one file of a log ended."""

    path: Path
    size: int = 0
    end: int = 0  # the byte after the last complete record read
    footer: bool = False
    truncated: bool = False
    reason: str = ""


class _Bad(Exception):
    """A record that cannot be used (its reason); ``rest`` records read before the problem still count."""

    def __init__(self, reason: str, rest: list | None = None):
        super().__init__(reason)
        self.reason = reason
        self.rest = rest or []


def _decompress(compression: str, data, declared: int, cap: int) -> bytes:
    """A chunk's records, decompressed into at most ``declared`` (<= ``cap``) bytes."""
    if declared > cap:
        raise _Bad(f"it declares {declared} bytes ({_size(declared)}) uncompressed, over the "
                   f"{_size(cap)} a chunk may have: refused without decompressing")
    if compression == "":
        if len(data) != declared:
            raise _Bad(f"uncompressed, it holds {len(data)} bytes but declares {declared}")
        return bytes(data)
    if compression == "zstd":
        import zstandard

        out = bytearray(declared + 1)
        view = memoryview(out)
        n = 0
        try:
            reader = zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True)
            while n <= declared:
                k = reader.readinto(view[n:])
                if not k:
                    break
                n += k
        except zstandard.ZstdError as e:
            raise _Bad(f"its zstd data cannot be decompressed ({reason_of(e)})") from None
    elif compression == "lz4":
        import lz4.frame

        d = lz4.frame.LZ4FrameDecompressor()
        try:
            out = d.decompress(bytes(data), max_length=declared + 1)
        except RuntimeError as e:
            raise _Bad(f"its lz4 data cannot be decompressed ({reason_of(e)})") from None
        n = len(out)
        if n <= declared and not d.eof:
            raise _Bad("its lz4 frame is incomplete")
    else:
        raise _Bad(f"unknown compression {compression!r} (MCAP has {', '.join(map(repr, _COMPRESSIONS))})")
    if n > declared:
        raise _Bad(f"it decompresses to more than the {declared} bytes it declares: refused after "
                   f"{declared + 1} bytes")
    if n < declared:
        raise _Bad(f"it decompresses to {n} bytes, not the {declared} it declares")
    if compression == "zstd":
        view.release()
        del out[n:]  # in place: no second copy of the chunk
    return out


def _parse(op: int, body: bytes):
    """One non-chunk record from its body (mcap.records), or ``_Bad``."""
    from mcap import records as R
    from mcap.data_stream import ReadDataStream

    if op == _OP_MESSAGE:
        if len(body) < 22:
            raise _Bad(f"a message record needs at least 22 bytes, this one has {len(body)}")
        cid, seq, lt, pt = struct.unpack_from("<HIQQ", body, 0)
        return R.Message(channel_id=cid, sequence=seq, log_time=lt, publish_time=pt, data=bytes(body[22:]))
    cls = {_OP_SCHEMA: R.Schema, _OP_CHANNEL: R.Channel, _OP_ATTACHMENT: R.Attachment, _OP_METADATA: R.Metadata,
           _OP_HEADER: R.Header, _OP_FOOTER: R.Footer, _OP_DATA_END: R.DataEnd}[op]
    stream = ReadDataStream(io.BytesIO(body))
    try:
        rec = cls.read(stream)
    except Exception as e:  # EndOfFile, UnicodeDecodeError, struct.error: the record's own fields do not fit
        raise _Bad(f"its fields cannot be read ({reason_of(e) if str(e) else 'it ends early'})") from None
    if op == _OP_ATTACHMENT:
        (crc,) = struct.unpack_from("<I", body, len(body) - 4) if len(body) >= 4 else (0,)
        if crc and zlib.crc32(memoryview(body)[:-4]) != crc:
            raise _Bad(f"CRC mismatch (recorded {crc:#010x}, computed {zlib.crc32(memoryview(body)[:-4]):#010x})")
    elif stream.count != len(body):
        raise _Bad(f"its fields take {stream.count} of its {len(body)} bytes")
    return rec


def _chunk_header(head, length: int) -> tuple[int, int, int, int, str, int]:
    """``(start, end, declared size, crc, compression, offset of the data)`` of a chunk record, or ``_Bad``.

    ``head``: the first bytes of the record's body (at least 64, or all), ``length``: the body's length.
    """
    if length < 40 or len(head) < 40:
        raise _Bad(f"a chunk record needs at least 40 bytes, this one has {length}")
    start, end, usize, crc, clen = struct.unpack_from("<QQQII", head, 0)
    if clen > 16 or 32 + clen + 8 > min(length, len(head)):
        raise _Bad(f"its compression name would be {clen} bytes long")
    try:
        comp = bytes(head[32:32 + clen]).decode()
    except UnicodeDecodeError:
        raise _Bad("its compression name is not text") from None
    (dlen,) = struct.unpack_from("<Q", head, 32 + clen)
    o = 32 + clen + 8
    if dlen != length - o:
        raise _Bad(f"it declares {dlen} bytes of records, the record holds {length - o}")
    return start, end, usize, crc, comp, o


def _chunk_records(body, cap: int) -> list:
    """The records of a chunk record's body (decompressed within ``cap``, CRC checked), or ``_Bad``."""
    _, _, usize, crc, comp, o = _chunk_header(body[:64], len(body))
    raw = _decompress(comp, memoryview(body)[o:], usize, cap)
    if crc and zlib.crc32(raw) != crc:
        raise _Bad(f"CRC mismatch of its {usize} uncompressed bytes (recorded {crc:#010x}, "
                   f"computed {zlib.crc32(raw):#010x})")
    out: list = []
    p, n = 0, len(raw)
    while p < n:
        if n - p < 9:
            raise _Bad(f"its records end inside a record header at chunk byte {p}", out)
        op, ln = struct.unpack_from("<BQ", raw, p)
        if op not in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE):
            raise _Bad(f"at chunk byte {p} a record with opcode {op:#04x}, which a chunk cannot hold: "
                       f"the rest of the chunk ({n - p} bytes) is skipped", out)
        if ln > n - p - 9:
            raise _Bad(f"at chunk byte {p} a {_OP_NAMES[op]} record of {ln} bytes, longer than the "
                       f"{n - p - 9} left in the chunk", out)
        try:
            out.append(_parse(op, raw[p + 9:p + 9 + ln]))
        except _Bad as e:
            raise _Bad(f"the {_OP_NAMES[op]} record at chunk byte {p}: {e.reason}", out) from None
        p += 9 + ln
    return out


def _le(arr: np.ndarray, at: np.ndarray, n: int) -> np.ndarray:
    """The little-endian unsigned ``n``-byte integers of ``arr`` at offsets ``at`` (uint64)."""
    out = np.zeros(len(at), dtype=np.uint64)
    for k in range(n):
        out |= arr[at + k].astype(np.uint64) << np.uint64(8 * k)
    return out


class _File:
    """One MCAP file read record by record (the module docstring)."""

    def __init__(self, f, size: int, path: Path, st: dict, cap: int):
        self.f, self.size, self.path, self.st, self.cap = f, size, path, st, cap

    def read_at(self, offset: int, n: int) -> bytes:
        self.f.seek(offset)
        return self.f.read(max(0, min(n, self.size - offset)))

    def bad(self, kind: str, reason: str, offset: int | None, size: int, **kw) -> None:
        self.st["bad"].append(BadRecord(self.path, kind, reason, offset, size, **kw))

    # -- the summary: channels and schemas again, for messages whose own were lost -----------------
    def summary(self) -> None:
        tail = 9 + 20 + 8
        if self.size < 8 + tail:
            return
        foot = self.read_at(self.size - tail, tail)
        op, ln = struct.unpack_from("<BQ", foot, 0)
        if op != _OP_FOOTER or ln != 20 or foot[-8:] != MAGIC:
            return
        start, _, crc = struct.unpack_from("<QQI", foot, 9)
        if not start or not 8 <= start < self.size - tail:
            return
        data = self.read_at(start, self.size - tail - start)
        if crc and zlib.crc32(foot[:25], zlib.crc32(data)) != crc:
            return  # a damaged summary is not used
        p = 0
        while p + 9 <= len(data):
            op, ln = struct.unpack_from("<BQ", data, p)
            if ln > len(data) - p - 9:
                return
            if op in (_OP_SCHEMA, _OP_CHANNEL):
                try:
                    rec = _parse(op, data[p + 9:p + 9 + ln])
                except _Bad:
                    return
                self.st["summary_schemas" if op == _OP_SCHEMA else "summary_channels"][rec.id] = rec
            p += 9 + ln

    # -- resuming after lost framing -----------------------------------------------------------------
    def plausible(self, c: int) -> bool:
        """Is there a chunk, attachment, metadata, data-end or footer record at byte ``c`` that checks out?"""
        head = self.read_at(c, 9 + 64)
        if len(head) < 9:
            return False
        op, ln = struct.unpack_from("<BQ", head, 0)
        left = self.size - c - 9
        if ln > left:
            return False
        if op == _OP_FOOTER:
            return ln == 20 and c + 9 + 20 + 8 == self.size and self.read_at(c + 29, 8) == MAGIC
        if op == _OP_DATA_END:
            if ln != 4:
                return False
            nxt = self.read_at(c + 13, 1)
            return bool(nxt) and nxt[0] in (_OP_SCHEMA, _OP_CHANNEL, _OP_CHUNK_INDEX, _OP_ATTACHMENT_INDEX,
                                            _OP_STATISTICS, _OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_FOOTER)
        if op == _OP_CHUNK:
            try:
                _, _, usize, _, comp, _ = _chunk_header(head[9:], ln)
            except _Bad:
                return False
            if comp not in _COMPRESSIONS or usize > self.cap:
                return False
            try:
                _chunk_records(self.read_at(c + 9, ln), self.cap)
            except _Bad:
                return False
            return True
        if op in (_OP_ATTACHMENT, _OP_METADATA):
            if ln > 64 << 20 and op == _OP_METADATA:
                return False
            try:
                _parse(op, self.read_at(c + 9, ln))
            except _Bad:
                return False
            if op == _OP_ATTACHMENT:  # only one with a CRC counts: anything parses as an attachment without one
                return struct.unpack("<I", self.read_at(c + 9 + ln - 4, 4))[0] != 0
            return True
        return False

    def resync(self, start: int) -> int | None:
        """The offset of the next record from ``start`` on that checks out (``plausible``), or None.

        The candidates' opcode and length are screened in bulk (numpy) first: in
        compressed or random bytes almost no length fits what is left of the file.
        """
        p = start
        while p < self.size:
            window = self.read_at(p, _WINDOW + 80)
            arr = np.frombuffer(window, dtype=np.uint8)
            pos = np.flatnonzero(np.isin(arr[:_WINDOW], _RESYNC_OPS))
            pos = pos[pos + 9 <= len(arr)]
            if len(pos):
                op, ln = arr[pos], _le(arr, pos + 1, 8)
                left = (self.size - p - 9 - pos).astype(np.uint64)
                keep = (ln <= left) & (((op == _OP_FOOTER) & (ln == 20)) | ((op == _OP_DATA_END) & (ln == 4))
                                       | ((op == _OP_CHUNK) & (ln >= 40)) | ((op == _OP_ATTACHMENT) & (ln >= 36))
                                       | ((op == _OP_METADATA) & (ln >= 8)))
                pos, op, ln = pos[keep], op[keep], ln[keep]
                # a chunk's compression name ("", "lz4", "zstd") and data length must fit its record length
                full = pos + 9 + 48 <= len(arr)
                chunk = (op == _OP_CHUNK) & full
                if chunk.any():
                    clen = np.zeros(len(pos), dtype=np.uint64)
                    clen[chunk] = _le(arr, pos[chunk] + 9 + 28, 4)
                    fits = chunk & ((clen == 0) | (clen == 3) | (clen == 4))
                    dlen = np.zeros(len(pos), dtype=np.uint64)
                    dlen[fits] = _le(arr, pos[fits] + 9 + 32 + clen[fits].astype(np.int64), 8)
                    bad = chunk & ~(fits & (dlen == ln - np.uint64(40) - clen))
                    pos = pos[~bad]
                for c in pos:
                    if self.plausible(p + int(c)):
                        return p + int(c)
            p += _WINDOW
        return None


    # -- the data section ----------------------------------------------------------------------------
    def records(self) -> Iterator[Any]:
        st = self.st
        pos = 8
        crc = zlib.crc32(MAGIC)
        resumed = False
        while True:
            if pos >= self.size:
                st.update(truncated=True, reason=f"the file ends after its last complete record (byte {pos}) "
                                                 "with no footer (cut short, e.g. by a crash)")
                return
            if self.size - pos < 9:
                st.update(truncated=True, reason=f"the file ends inside a record header at byte {pos} "
                                                 "(cut short, e.g. by a crash)")
                return
            head = self.read_at(pos, 9)
            op, ln = struct.unpack_from("<BQ", head, 0)
            left = self.size - pos - 9
            problem = ""
            if op not in _OP_NAMES:
                problem = f"a record with opcode {op:#04x}, which is not an MCAP record"
            elif ln > left:
                problem = f"a {_OP_NAMES[op]} record of {ln} bytes, longer than the {left} left in the file"
            if problem:
                nxt = self.resync(pos + 1)
                if nxt is None:
                    st.update(truncated=True, reason=f"the file ends inside a record at byte {pos} ({problem}): "
                                                     "cut short, e.g. by a crash")
                    return
                self.bad("bytes", f"{problem}; reading resumed at the next readable record, byte {nxt}",
                         pos, nxt - pos)
                pos, resumed = nxt, True
                continue
            body = self.read_at(pos + 9, ln)
            end = pos + 9 + ln
            if op == _OP_DATA_END:
                try:
                    rec = _parse(op, body)
                except _Bad as e:
                    self.bad("record", f"the data end record: {e.reason}", pos, ln)
                else:
                    if rec.data_section_crc and rec.data_section_crc != crc and not resumed:
                        self.bad("record", f"the data section's CRC does not match (recorded "
                                           f"{rec.data_section_crc:#010x}, computed {crc:#010x}): some record "
                                           "before it differs from what was written", pos, 0)
                st["data_end"] = True
            crc = zlib.crc32(body, zlib.crc32(head, crc))
            if op == _OP_CHUNK:
                try:
                    recs = _chunk_records(body, self.cap)
                except _Bad as e:
                    recs = e.rest
                    start = end_t = None
                    if len(body) >= 16:
                        start, end_t = struct.unpack_from("<QQ", body, 0)
                    self.bad("chunk", e.reason + (f"; its {len(recs)} record(s) before that are kept" if recs else
                                                  "; the chunk is skipped, reading goes on after it"),
                             pos, 9 + ln, log_time=start, last_log_time=end_t)
                st["end"] = end
                for r in recs:
                    st["records"] += 1
                    yield r
            elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_ATTACHMENT, _OP_METADATA, _OP_HEADER,
                        _OP_FOOTER):
                try:
                    rec = _parse(op, body)
                except _Bad as e:
                    kind = "attachment" if op == _OP_ATTACHMENT else "record"
                    self.bad(kind, f"the {_OP_NAMES[op]} record: {e.reason}; skipped", pos, 9 + ln)
                    if op == _OP_FOOTER:
                        st.update(truncated=True, reason=f"its footer at byte {pos} cannot be read ({e.reason})")
                        return
                    st["end"] = end
                    pos = end
                    continue
                st["end"] = end
                st["records"] += 1
                if op == _OP_FOOTER:
                    st["footer"] = True
                    yield rec
                    tail = self.read_at(end, 8)
                    if tail != MAGIC:
                        st.update(truncated=True, reason=f"bad trailing magic after the footer (at byte {end})")
                    elif end + 8 < self.size:
                        self.bad("bytes", "data after the end of the MCAP file, ignored", end + 8,
                                 self.size - end - 8)
                    return
                yield rec
            st["end"] = end
            pos = end


def iter_records(path: str | Path, status: dict | None = None, *, max_chunk_bytes: int = MAX_CHUNK_BYTES
                 ) -> Iterator[Any]:
    """The usable records of an MCAP file, in file order (chunks broken up, CRCs checked).

    Damaged records are skipped and listed in ``status["bad"]`` (:class:`BadRecord`);
    where the file ends inside a record, ``status["truncated"]`` is True and
    ``status["reason"]`` says where and why. ``status["summary_channels"]`` and
    ``status["summary_schemas"]`` hold, by id, the channel and schema records of the
    file's summary (a complete file repeats them there), for messages whose own
    channel record was in a damaged chunk. Not an MCAP file: :class:`LogError`.
    """
    st = status if status is not None else {}
    path = Path(path)
    st.update(truncated=False, reason="", footer=False, records=0, bad=[], size=0, end=0, data_end=False,
              summary_channels={}, summary_schemas={})
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        st["size"] = size
        magic = f.read(8)
        if magic != MAGIC:
            if not magic:
                raise LogError(f"{path}: an empty file, not an MCAP log")
            raise LogError(f"{path}: not an MCAP file (it does not begin with the MCAP magic)")
        st["end"] = 8
        reader = _File(f, size, path, st, max_chunk_bytes)
        reader.summary()
        yield from reader.records()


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
    # channel kind ("inputs", "outputs", "errors", "corrections") -> the BadRecord of its undecodable message
    unreadable: dict = field(default_factory=dict)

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
    bad: list[BadRecord] = field(default_factory=list)  # what could not be read or decoded, in file order
    files: list[FileState] = field(default_factory=list)
    recovery: dict = field(default_factory=dict)  # the "aerorom.recovered" metadata record, if any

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


def _decode(dec, data: bytes) -> tuple[Any, str]:
    """``(value, "")`` or ``(None, reason)``: aerorom's messages are all maps."""
    try:
        value = dec(data)
    except Exception as e:  # msgpack/json errors, RecursionError on hostile nesting
        return None, f"cannot be decoded ({reason_of(e)}; {_preview(data)})"
    if not isinstance(value, dict):
        return None, f"decodes to a {type(value).__name__}, not a map ({_preview(data)})"
    return value, ""


class _Channels:
    """A file's channels by id: ``(sid, kind, decoder or None, encoding, topic, named)``; foreign topics: None."""

    def __init__(self, status: dict):
        self.known: dict[int, Any] = {}
        self.status = status

    def add(self, rec) -> None:
        parsed = C.parse_topic(rec.topic)
        if parsed is None:
            self.known[rec.id] = None
            return
        try:
            dec = C.decoder(rec.message_encoding)
        except ValueError:
            dec = None
        key, kind = parsed
        named = C.topic_layout(rec.topic) == "named"
        if named:  # the topic names the ROM and the ordinal; the session id is in the channel's metadata
            sid = (rec.metadata or {}).get("session")
            key = sid if isinstance(sid, str) and sid else key
        self.known[rec.id] = (key, kind, dec, rec.message_encoding, rec.topic, named)

    def get(self, cid: int):
        """The channel, from the summary when its own record was lost (KeyError: known nowhere)."""
        if cid not in self.known:
            rec = self.status.get("summary_channels", {}).get(cid)
            if rec is None:
                raise KeyError(cid)
            self.add(rec)
        return self.known[cid]


def read_log(paths: str | Path | Iterable[str | Path], *, max_chunk_bytes: int = MAX_CHUNK_BYTES) -> Log:
    """Read a log (one file, several files of a rotated log in order, or a folder of them).

    What cannot be read or decoded is skipped and listed in ``Log.bad``; a message
    that cannot be decoded is also marked on its exchange (``Exchange.unreadable``)
    or, on an events channel, kept as an event of kind ``unreadable``.
    """
    from mcap.records import Attachment, Channel, Message, Metadata

    if isinstance(paths, (str, Path)):
        paths = [paths]
    files = log_files(paths)
    log = Log(paths=files)
    for path in files:
        status: dict = {}
        chans = _Channels(status)
        lost: dict[int, BadRecord] = {}  # channel id -> messages whose channel is known nowhere
        drained = 0
        for rec in iter_records(path, status, max_chunk_bytes=max_chunk_bytes):
            if len(status["bad"]) > drained:  # in file order with the undecodable messages
                log.bad.extend(status["bad"][drained:])
                drained = len(status["bad"])
            if isinstance(rec, Message):
                try:
                    ch = chans.get(rec.channel_id)
                except KeyError:
                    b = lost.get(rec.channel_id)
                    if b is None:
                        b = lost[rec.channel_id] = BadRecord(
                            path, "message", "its channel record is in no readable part of the file "
                            "(lost with a damaged chunk?): the messages cannot be placed", None, 0,
                            topic=f"channel id {rec.channel_id}", log_time=rec.log_time, sequence=rec.sequence,
                            count=0)
                        log.bad.append(b)
                    b.count += 1
                    b.last_log_time = rec.log_time
                    continue
                if ch is None:
                    continue  # not an aerorom topic
                sid, kind, dec, encoding, topic, named = ch
                if dec is None:
                    value, why = None, (f"its channel's message encoding {encoding!r} is not one aerorom "
                                        f"writes ({', '.join(C.ENCODINGS)})")
                else:
                    value, why = _decode(dec, rec.data)
                if named and not why and sid is not None:
                    value, why = _unname(log, sid, kind, value, rec.data)
                if why:
                    b = BadRecord(path, "message", why, None, 0, topic=topic, log_time=rec.log_time,
                                  sequence=rec.sequence)
                    log.bad.append(b)
                    _add_unreadable(log, sid, kind, b, rec)
                    continue
                _add_message(log, path, sid, kind, value, rec)
            elif isinstance(rec, Channel):
                if C.parse_topic(rec.topic) is not None:
                    log.encodings.add(rec.message_encoding)
                chans.add(rec)
            elif isinstance(rec, Attachment):
                if rec.media_type == C.ROM_MEDIA_TYPE or rec.name.endswith(".arom"):
                    h = "sha256:" + rec.name.rsplit("/", 1)[-1].removesuffix(".arom")
                    log.roms.setdefault(h, rec.data)
            elif isinstance(rec, Metadata):
                log.metadata.append((rec.name, dict(rec.metadata)))
        log.bad.extend(status["bad"][drained:])
        log.files.append(FileState(path, status["size"], status["end"], status["footer"], status["truncated"],
                                   status["reason"]))
        if status.get("truncated"):
            log.truncated = True
            log.truncation = f"{path}: {status['reason']}"
    if not any(name == C.METADATA_LOG for name, _ in log.metadata):
        why = f"not an aerorom log (no '{C.METADATA_LOG}' metadata record)"
        if log.bad:
            why = (f"no readable '{C.METADATA_LOG}' metadata record ({len(log.bad)} unreadable part(s), "
                   f"the first: {log.bad[0]})")
        raise LogError(f"{', '.join(map(str, files))}: {why}")
    for name, data in log.metadata:
        if name == "aerorom.recovered":
            log.recovery = data
            if data.get("truncated") == "true":
                log.recovered = True
                log.truncation = log.truncation or f"recovered from a truncated log ({data.get('reason', '')})"
    if log.truncated or log.recovered:
        _drop_cut_exchanges(log)
    return log


def _unname(log: Log, sid: str, kind: str, value: dict, data: bytes) -> tuple[Any, str]:
    """A named-layout message in the legacy shapes (the session's ``open`` names order the values)."""
    s = log.sessions.get(sid)
    try:
        return C.from_named(kind, value, s.info if s is not None else None), ""
    except (ValueError, TypeError) as e:
        return None, f"does not fit the named layout ({reason_of(e)}; {_preview(data)})"


def _add_unreadable(log: Log, sid: str | None, kind: str, bad: BadRecord, rec) -> None:
    """An undecodable message, kept in its place: on its exchange, or as an ``unreadable`` event."""
    if sid is None:
        return
    s = log.sessions.get(sid)
    if s is None:
        # the first word of a session is its open event: an unreadable one leaves it without options
        s = log.sessions[sid] = LoggedSession(sid, {}, continued=kind != "events")
    if kind == "events":
        ev = {"kind": "unreadable", "detail": {"topic": bad.topic, "log_time": bad.log_time, "reason": bad.reason}}
        s.records.append(("event", ev))
        log.timeline.append(("event", sid, ev))
        return
    k = rec.sequence
    if kind == "inputs":
        x = Exchange(k=k, log_time=rec.log_time, request={}, request_bytes=rec.data, unreadable={"inputs": bad})
        s.exchanges[k] = x
        s.records.append(("exchange", x))
        log.timeline.append(("exchange", sid, x))
        return
    x = s.exchanges.get(k)
    if x is not None:
        x.unreadable[kind] = bad


def _complete(x: Exchange) -> bool:
    if x.unreadable:
        return True  # reported as unreadable, not as cut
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
