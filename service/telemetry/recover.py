"""``aerorom recover LOG -o OUT``: turn a truncated or damaged MCAP log into a valid one.

A log cut short (a crash, a kill -9) has no summary and no footer, so indexed
readers (``mcap.reader.make_reader``, most tools) refuse it. :func:`recover`
reads it sequentially with :func:`~.reader.iter_records` and writes every
usable schema, channel, message, attachment and metadata record, in the same
order, to a new file with fresh indexes, summary and footer, plus a metadata
record ``aerorom.recovered`` saying what was done.

Damage in the middle costs only what is damaged: a chunk that cannot be read
(CRC, compression, a declared size over the cap, a decompression bomb) or
bytes with no record framing are skipped and reading resumes with the next
readable record, so every valid message after them is kept. What was dropped
is listed in the report and in ``aerorom.recovered`` (``dropped``,
``dropped_detail``); messages that cannot be decoded are named too but kept
verbatim (``replay --verify`` reports them again). A complete log goes
through unchanged in content (it is rewritten with fresh indexes).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from . import channels as C
from .reader import BadRecord, LogError, _decode, iter_records

__all__ = ["recover", "RecoverReport"]

_LIST = 50  # dropped / undecodable parts listed in the summary (all are counted)


@dataclass
class RecoverReport:
    source: Path
    output: Path
    truncated: bool
    reason: str
    messages: int
    attachments: int
    metadata: int
    channels: int
    dropped: list[BadRecord] = field(default_factory=list)  # skipped: not in the output
    undecodable: list[BadRecord] = field(default_factory=list)  # messages copied verbatim that do not decode
    notes: list[BadRecord] = field(default_factory=list)  # problems that skipped nothing (a data-section CRC)

    def summary(self) -> str:
        state = f"truncated ({self.reason})" if self.truncated else "complete"
        if self.dropped:
            state += f", {len(self.dropped)} unreadable part(s) dropped"
        lines = [f"{self.source}: {state}; wrote {self.output}: {self.messages} message(s) on {self.channels} "
                 f"channel(s), {self.attachments} attachment(s), {self.metadata} metadata record(s)"]
        if self.dropped:
            lines.append("dropped (not in the output; reading went on after each):")
            lines.extend(f"  {b}" for b in self.dropped[:_LIST])
            if len(self.dropped) > _LIST:
                lines.append(f"  ... {len(self.dropped) - _LIST} more")
        if self.undecodable:
            lines.append("kept verbatim, but they cannot be decoded (replay --verify reports them):")
            lines.extend(f"  {b}" for b in self.undecodable[:_LIST])
            if len(self.undecodable) > _LIST:
                lines.append(f"  ... {len(self.undecodable) - _LIST} more")
        lines.extend(f"noticed: {b}" for b in self.notes)
        return "\n".join(lines)


def recover(log: str | Path, out: str | Path, *, chunk_size: int = 1 << 20) -> RecoverReport:
    """Rewrite ``log`` (possibly truncated or damaged) as a valid, indexed MCAP file ``out``."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    src, dst = Path(log), Path(out)
    if src.resolve() == dst.resolve():
        raise LogError(f"recover writes a new file: the output {dst} must differ from the log")
    if not src.is_file():
        raise LogError(f"log {src} does not exist" if not src.exists() else f"log {src} is not a file")
    status: dict = {}
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    decoders: dict[int, tuple] = {}  # source channel id -> (topic, decoder or None, encoding)
    undecodable: list[BadRecord] = []
    lost: dict[int, BadRecord] = {}
    n_msg = n_att = n_meta = 0
    tmp = dst.with_name(dst.name + ".tmp")
    dst.parent.mkdir(parents=True, exist_ok=True)

    def schema(sid: int) -> int:
        if sid in schema_ids or sid == 0:
            return schema_ids.get(sid, 0)
        rec = status.get("summary_schemas", {}).get(sid)
        if rec is None:
            return 0
        schema_ids[sid] = w.register_schema(rec.name, rec.encoding, rec.data)
        return schema_ids[sid]

    def channel(rec) -> None:
        channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding, schema(rec.schema_id),
                                                 dict(rec.metadata))
        try:
            dec = C.decoder(rec.message_encoding) if C.parse_topic(rec.topic) is not None else None
        except ValueError:
            dec = False
        decoders[rec.id] = (rec.topic, dec, rec.message_encoding)

    try:
        with open(tmp, "wb") as f:
            w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            started = False
            for rec in iter_records(src, status):
                if isinstance(rec, Header):
                    if not started:
                        w.start(profile=rec.profile, library=f"{rec.library} (recovered)".strip())
                        started = True
                    continue
                if not started:
                    w.start()
                    started = True
                if isinstance(rec, Schema):
                    if rec.id not in schema_ids:
                        schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channel_ids:
                        channel(rec)
                elif isinstance(rec, Message):
                    if rec.channel_id not in channel_ids:
                        known = status.get("summary_channels", {}).get(rec.channel_id)
                        if known is None:  # its channel record was lost: the message cannot be placed
                            b = lost.get(rec.channel_id)
                            if b is None:
                                b = lost[rec.channel_id] = BadRecord(
                                    src, "message", "its channel record is in no readable part of the file "
                                    "(lost with a damaged chunk?): dropped", None, 0,
                                    topic=f"channel id {rec.channel_id}", log_time=rec.log_time,
                                    sequence=rec.sequence, count=0)
                            b.count += 1
                            b.last_log_time = rec.log_time
                            continue
                        channel(known)
                    topic, dec, encoding = decoders[rec.channel_id]
                    if dec is not None:
                        why = (f"its channel's message encoding {encoding!r} is not one aerorom writes"
                               if dec is False else _decode(dec, rec.data)[1])
                        if why:
                            undecodable.append(BadRecord(src, "message", why, None, 0, topic=topic,
                                                         log_time=rec.log_time, sequence=rec.sequence))
                    w.add_message(channel_ids[rec.channel_id], log_time=rec.log_time, data=rec.data,
                                  publish_time=rec.publish_time, sequence=rec.sequence)
                    n_msg += 1
                elif isinstance(rec, Attachment):
                    w.add_attachment(create_time=rec.create_time, log_time=rec.log_time, name=rec.name,
                                     media_type=rec.media_type, data=rec.data)
                    n_att += 1
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                    n_meta += 1
                # indexes, statistics, summary offsets, data end and footer are written afresh
            if not started:
                raise LogError(f"{src}: nothing recoverable (not even an MCAP header)")
            dropped = [b for b in status.get("bad", []) if b.size] + list(lost.values())
            w.add_metadata("aerorom.recovered", {
                "source": src.name, "truncated": str(bool(status.get("truncated"))).lower(),
                "reason": status.get("reason", ""), "messages": str(n_msg),
                "dropped": str(len(dropped)),
                "dropped_detail": "; ".join(str(b) for b in dropped[:_LIST]),
                "dropped_records": json.dumps([b.as_dict() for b in dropped[:1000]]),
                "undecodable": str(len(undecodable)),
            })
            w.finish()
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(dst)
    notes = [b for b in status.get("bad", []) if not b.size]
    return RecoverReport(src, dst, bool(status.get("truncated")), status.get("reason", ""), n_msg, n_att, n_meta,
                         len(channel_ids), dropped=dropped, undecodable=undecodable, notes=notes)
