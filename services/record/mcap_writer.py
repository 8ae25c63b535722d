"""mcap's Writer made cheap per message for the logger: `McapWriter.add_message` packs a
record in one go and the message index in one call (the same bytes as the stock writer:
tested)."""

from __future__ import annotations

import io
import itertools
import struct
from collections.abc import Callable
from typing import Any

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
"""An MCAP Message record up to its data: opcode, record length, channel id, sequence, log
time, publish time (the layout of mcap.records.Message.write)."""


class _MessageIndex(MessageIndex):
    """mcap's MessageIndex written in one pack instead of two calls per message."""

    def write(self, stream: Any) -> None:
        recs = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write(struct.pack(f"<HI{2 * len(recs)}Q", self.channel_id, 16 * len(recs),
                                 *itertools.chain.from_iterable(recs)))
        stream.finish_record()


class McapWriter(Writer):
    """mcap's Writer with ``add_message`` in one function: the record packed in one go into the
    open chunk, the same indexes and statistics kept (the stock method builds a Message object
    and writes it field by field: 3x the time). Bytes identical to the stock method's (tested);
    when this mcap version's internals are not the ones it knows, the stock method is used."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._fast = False
        chunk = getattr(self, "_Writer__chunk_builder", None)
        stats = getattr(self, "_Writer__statistics", None)
        if (chunk is not None and stats is not None
                and hasattr(chunk, "message_indices") and hasattr(chunk, "num_messages")
                and isinstance(getattr(chunk.record_writer, "_buffer", None), io.BytesIO)
                and hasattr(stats, "channel_message_counts")
                and hasattr(self, "_Writer__finalize_chunk")):
            self._chunk, self._stats, self._fast = chunk, stats, True
            self._chunk_size: int = self._Writer__chunk_size  # type: ignore[attr-defined]
            self._finalize: Callable[[], None] = self._Writer__finalize_chunk  # type: ignore[attr-defined]

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        if not self._fast:
            super().add_message(channel_id, log_time, data, publish_time, sequence)
            return
        st, cb = self._stats, self._chunk
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        buf = cb.record_writer._buffer
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _MessageIndex(channel_id=channel_id,
                                                                   records=[])
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence,
                                     log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._chunk_size:
            self._finalize()
