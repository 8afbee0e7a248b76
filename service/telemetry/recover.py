"""``aerorom recover LOG -o OUT``: turn a truncated MCAP log (a crash, a kill -9) into a valid one.

A log cut short has no summary and no footer, so indexed readers
(``mcap.reader.make_reader``, most tools) refuse it. :func:`recover` reads it
sequentially and stops at the first incomplete record (a short read, a
chunk whose CRC or compression does not check out), then writes every
complete schema, channel, message, attachment and metadata record, in the
same order, to a new file with fresh indexes, summary and footer, plus a
metadata record ``aerorom.recovered`` saying what was done. A complete log
goes through unchanged in content (it is rewritten with fresh indexes).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .reader import LogError, iter_records

__all__ = ["recover", "RecoverReport"]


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

    def summary(self) -> str:
        state = f"truncated ({self.reason})" if self.truncated else "complete"
        return (f"{self.source}: {state}; wrote {self.output}: {self.messages} message(s) on {self.channels} "
                f"channel(s), {self.attachments} attachment(s), {self.metadata} metadata record(s)")


def recover(log: str | Path, out: str | Path, *, chunk_size: int = 1 << 20) -> RecoverReport:
    """Rewrite ``log`` (possibly truncated) as a valid, indexed MCAP file ``out``."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    src, dst = Path(log), Path(out)
    if src.resolve() == dst.resolve():
        raise LogError(f"recover writes a new file: the output {dst} must differ from the log")
    status: dict = {}
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    n_msg = n_att = n_meta = 0
    tmp = dst.with_name(dst.name + ".tmp")
    dst.parent.mkdir(parents=True, exist_ok=True)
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
                    channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                             schema_ids.get(rec.schema_id, 0), dict(rec.metadata))
            elif isinstance(rec, Message):
                cid = channel_ids.get(rec.channel_id)
                if cid is None:
                    continue  # its channel record was lost: cannot be decoded
                w.add_message(cid, log_time=rec.log_time, data=rec.data, publish_time=rec.publish_time,
                              sequence=rec.sequence)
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
        w.add_metadata("aerorom.recovered", {
            "source": src.name, "truncated": str(bool(status.get("truncated"))).lower(),
            "reason": status.get("reason", ""), "messages": str(n_msg),
        })
        w.finish()
    tmp.replace(dst)
    return RecoverReport(src, dst, bool(status.get("truncated")), status.get("reason", ""), n_msg, n_att, n_meta,
                         len(channel_ids))
