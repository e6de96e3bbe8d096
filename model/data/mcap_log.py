"""Reading the messages of one MCAP file with bounded memory, whatever shape the file is in.

Three ways to read, chosen once when the file is opened (see NOTES.md on mcap 1.6):

* ``indexed``: the summary has chunk indexes. Messages are read in log-time order
  (``log_time_order=True`` streams chunk by chunk; ``False`` would decompress every chunk first), and a
  time window or a topic filter seeks through the chunk index instead of scanning.
  Within that mode, :meth:`McapLog.payloads` reads chunks itself (the library's record parsers, then
  message payloads sliced out of the decompressed chunk without copies) whenever the chunks it needs do not
  overlap in time, which gives the same log-time order as the library's merge at a fraction of the copies.
* ``linear``: no summary or no chunk index (unchunked recordings). Messages are read in file order
  (``log_time_order=False``; ``True`` would sort the whole file in memory).
* ``salvage``: the summary cannot be read (the recorder died mid-write). Messages are read in file order
  up to the cut; what lies after it is lost, and :attr:`McapLog.salvage` says so.

Each :meth:`McapLog.messages` call opens the file afresh, so a log can be iterated any number of times and
its handle closes with the iterator.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from model.data.mcap_messages import SUPPORTED_ENCODINGS, message_kind
from model.errors import InputError

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class ChannelInfo:
    """One channel of the log.

    Attributes:
        id, topic: the channel's id and topic name.
        schema_name, schema_encoding: ``"sensor_msgs/msg/Image"``, ``"ros2msg"`` (empty without a schema).
        message_encoding: ``"cdr"``, ``"protobuf"``...
        kind: what tgvo reads it as (:func:`model.data.mcap_messages.message_kind`), or None.
        count: number of messages (from the summary statistics or the scan; -1 when unknown).
    """

    id: int
    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    kind: str | None
    count: int = -1
    schema_id: int = 0

    @property
    def decodable(self) -> bool:
        """True when the (message, schema) encodings are ones our decoders read."""
        return (self.message_encoding, self.schema_encoding) in SUPPORTED_ENCODINGS


class McapLog:
    """An MCAP file: its channels, time span, and message iteration.

    Attributes:
        path: the file.
        mode: ``"indexed"``, ``"linear"`` or ``"salvage"`` (module docstring).
        channels: channel id -> :class:`ChannelInfo`.
        start_ns, end_ns: log time of the first and last message (0 when the log has none).
        salvage: None, or for a truncated file ``{"error", "messages_before_cut", "file_bytes"}``.
        threads: chunks decompressed ahead in parallel on the fast path (default :func:`default_threads`).

    Raises:
        InputError: the path is missing, is not a file, or is not an MCAP file.
    """

    def __init__(self, path: str | os.PathLike, threads: int | None = None) -> None:
        self.path = Path(path)
        self.threads = default_threads() if threads is None else max(1, int(threads))
        if not self.path.exists():
            raise InputError(f"{self.path}: file not found", code="not_found")
        if not self.path.is_file():
            raise InputError(f"{self.path}: not a file", code="not_mcap")
        with open(self.path, "rb") as fh:
            magic = fh.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise InputError(f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)",
                             code="not_mcap")
        self.file_bytes = self.path.stat().st_size
        self.salvage: dict[str, Any] | None = None
        self.channels: dict[int, ChannelInfo] = {}
        self._schemas: dict[int, Any] = {}
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        self._factories: list[Any] | None = None
        self.start_ns = 0
        self.end_ns = 0
        self._chunk_indexes: list[Any] = []
        summary = self._read_summary()
        if summary is not None:
            self.mode = "indexed" if summary.chunk_indexes else "linear"
            self._from_summary(summary)
        else:
            self.mode = "salvage" if self.salvage is not None else "linear"
            self._scan()

    # ------------------------------------------------------------------------------------ opening

    def _read_summary(self) -> Any:
        from mcap.reader import make_reader

        with open(self.path, "rb") as fh:
            try:
                return make_reader(fh).get_summary()
            except Exception as exc:  # the library raises assorted errors for a cut-off file
                self.salvage = {"error": f"{type(exc).__name__}: {exc}", "messages_before_cut": 0,
                                "file_bytes": self.file_bytes}
                return None

    def _from_summary(self, summary: Any) -> None:
        counts = summary.statistics.channel_message_counts if summary.statistics is not None else {}
        self._schemas = dict(summary.schemas)
        self._chunk_indexes = list(summary.chunk_indexes)
        for cid, channel in summary.channels.items():
            self._add_channel(channel, counts.get(cid, -1 if summary.statistics is None else 0))
        if summary.statistics is not None and summary.statistics.message_count:
            self.start_ns = summary.statistics.message_start_time
            self.end_ns = summary.statistics.message_end_time
        elif summary.chunk_indexes:
            self.start_ns = min(ci.message_start_time for ci in summary.chunk_indexes)
            self.end_ns = max(ci.message_end_time for ci in summary.chunk_indexes)

    def _add_channel(self, channel: Any, count: int) -> ChannelInfo:
        schema = self._schemas.get(channel.schema_id)
        info = ChannelInfo(
            id=channel.id,
            topic=channel.topic,
            schema_name=schema.name if schema is not None else "",
            schema_encoding=schema.encoding if schema is not None else "",
            message_encoding=channel.message_encoding,
            kind=message_kind(schema.name) if schema is not None else None,
            count=count,
            schema_id=channel.schema_id,
        )
        self.channels[channel.id] = info
        return info

    def _scan(self) -> None:
        """Learn channels, counts and the time span by reading the whole file in order (linear, salvage)."""
        counts: dict[int, int] = {}
        first, last = None, None
        for schema, channel, message in self._file_order_records():
            if channel.id not in self.channels:
                if schema is not None:
                    self._schemas[schema.id] = schema
                self._add_channel(channel, 0)
            counts[channel.id] = counts.get(channel.id, 0) + 1
            first = message.log_time if first is None else min(first, message.log_time)
            last = message.log_time if last is None else max(last, message.log_time)
        for cid, n in counts.items():
            self.channels[cid].count = n
        self.start_ns, self.end_ns = first or 0, last or 0
        if self.salvage is not None:
            self.salvage["messages_before_cut"] = sum(counts.values())

    # ------------------------------------------------------------------------------------ reading

    def _file_order_records(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                            end_ns: int | None = None) -> Iterator[tuple[Any, Any, Any]]:
        from mcap.reader import NonSeekingReader

        with open(self.path, "rb") as fh:
            reader = NonSeekingReader(fh, validate_crcs=self.salvage is not None)
            iterator = reader.iter_messages(topics=None if topics is None else list(topics), log_time_order=False,
                                            starting_at=start_ns, ending_before=end_ns)
            yield from self._guarded(iterator)

    def _guarded(self, iterator: Iterator[Any]) -> Iterator[Any]:
        """Pass messages through; at a cut (salvage) stop quietly, elsewhere turn library errors into InputError."""
        while True:
            try:
                item = next(iterator)
            except StopIteration:
                return
            except Exception as exc:
                if self.salvage is not None:
                    return
                raise InputError(f"{self.path}: corrupt MCAP data ({type(exc).__name__}: {exc})",
                                 code="mcap_corrupt") from None
            yield item

    def messages(self, topics: Iterable[str], start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[tuple[ChannelInfo, Any]]:
        """``(channel, message)`` for the messages of ``topics`` with ``start_ns <= log_time < end_ns``.

        Log-time order in ``indexed`` mode, file order otherwise. ``message.data`` is the serialised payload.
        """
        topics = list(topics)
        if not topics:
            return
        if start_ns is not None and end_ns is not None and end_ns <= start_ns:
            return
        if self.mode == "indexed":
            from mcap.reader import make_reader

            with open(self.path, "rb") as fh:
                reader = make_reader(fh)
                iterator = reader.iter_messages(topics=topics, log_time_order=True, starting_at=start_ns,
                                                ending_before=end_ns)
                for _, channel, message in self._guarded(iterator):
                    yield self.channels[channel.id], message
            return
        for schema, channel, message in self._file_order_records(topics, start_ns, end_ns):
            info = self.channels.get(channel.id)
            if info is None:  # a channel that the scan did not see (cannot happen for an unchanged file)
                if schema is not None:
                    self._schemas[schema.id] = schema
                info = self._add_channel(channel, -1)
            yield info, message

    def payloads(self, topics: Iterable[str], start_ns: int | None = None, end_ns: int | None = None,
                 head_bytes: int | None = None) -> Iterator[tuple[ChannelInfo, int, Any]]:
        """``(channel, log_time_ns, payload)`` like :meth:`messages`, in the same order.

        The payload is a ``memoryview`` into the decompressed chunk on the fast path (``indexed`` mode with
        non-overlapping chunks), else the message's ``bytes``. With ``head_bytes``, payloads may be cut to
        their first ``head_bytes`` bytes, located through the chunks' message indexes (an uncompressed chunk
        is then touched only where those heads lie).

        Chunks are read and decompressed ``threads`` at a time ahead of the consumer (zstd and lz4 release
        the GIL), so decompression overlaps with whatever the caller does with the frames.
        """
        topics = list(topics)
        chunks = self._chunks_for(topics, start_ns, end_ns) if self.mode == "indexed" else None
        if chunks is None:
            for channel, message in self.messages(topics, start_ns, end_ns):
                yield channel, message.log_time, message.data
            return
        wanted = {c.id: c for c in self.channels.values() if c.topic in set(topics)}
        with open(self.path, "rb") as fh:
            def reader(chunk_index: Any) -> Callable[[], list[tuple[ChannelInfo, int, Any]]]:
                if head_bytes is not None and set(wanted) & set(chunk_index.message_index_offsets):
                    return lambda: self._chunk_heads(fh, chunk_index, wanted, start_ns, end_ns, head_bytes)
                return lambda: self._chunk_payloads(fh, chunk_index, wanted, start_ns, end_ns)

            yield from _prefetched((reader(ci) for ci in chunks), self.threads)

    def _chunk_heads(self, fh: Any, chunk_index: Any, wanted: dict[int, ChannelInfo], start_ns: int | None,
                     end_ns: int | None, head_bytes: int) -> list[tuple[ChannelInfo, int, memoryview]]:
        """The first ``head_bytes`` of each wanted message of a chunk, found through its message indexes."""
        try:
            entries: list[tuple[int, int, ChannelInfo]] = []
            for channel_id, offset in chunk_index.message_index_offsets.items():
                channel = wanted.get(channel_id)
                if channel is None:
                    continue
                for log_time, position in _read_message_index(fh.fileno(), offset):
                    if (start_ns is None or log_time >= start_ns) and (end_ns is None or log_time < end_ns):
                        entries.append((log_time, position, channel))
            if not entries:
                return []
            entries.sort(key=lambda e: (e[0], e[1]))
            record, compression, uncompressed_size, records = self._map_chunk(fh, chunk_index)
            data = _decompress(compression, records, uncompressed_size)
            del record, records
            view = memoryview(data)
            out = []
            for log_time, position, channel in entries:
                opcode, length = struct.unpack_from("<BQ", view, position)
                if opcode != 0x05:
                    raise ValueError(f"message index points at opcode 0x{opcode:02x}")
                body = position + 9
                out.append((channel, log_time, view[body + 22:min(body + length, body + 22 + head_bytes)]))
            return out
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"{self.path}: corrupt MCAP chunk or message index at byte "
                             f"{chunk_index.chunk_start_offset} ({type(exc).__name__}: {exc})",
                             code="mcap_corrupt") from None

    def _map_chunk(self, fh: Any, chunk_index: Any) -> tuple[memoryview, str, int, memoryview]:
        """Memory-map one chunk record: ``(record view, compression, uncompressed size, records view)``."""
        start = chunk_index.chunk_start_offset
        base = start - start % mmap.ALLOCATIONGRANULARITY
        mapped = mmap.mmap(fh.fileno(), chunk_index.chunk_length + start - base, offset=base,
                           access=mmap.ACCESS_READ)
        record = memoryview(mapped)[start - base:]
        # Chunk record: opcode, length, start time, end time, uncompressed size, crc, compression, records.
        opcode, _, _, _, uncompressed_size, _, name_length = struct.unpack_from("<BQQQQII", record, 0)
        if opcode != 0x06:
            raise ValueError(f"expected a chunk record, found opcode 0x{opcode:02x}")
        compression = bytes(record[41:41 + name_length]).decode()
        (records_length,) = struct.unpack_from("<Q", record, 41 + name_length)
        records = record[49 + name_length:49 + name_length + records_length]
        return record, compression, uncompressed_size, records

    def _chunks_for(self, topics: list[str], start_ns: int | None, end_ns: int | None) -> list[Any] | None:
        """The chunks holding ``topics`` in the window, in time order, or None when they overlap in time."""
        ids = {c.id for c in self.channels.values() if c.topic in set(topics)}
        chunks = [
            ci for ci in self._chunk_indexes
            if (start_ns is None or ci.message_end_time >= start_ns)
            and (end_ns is None or ci.message_start_time < end_ns)
            and (not ci.message_index_offsets or ids & set(ci.message_index_offsets))
        ]
        chunks.sort(key=lambda ci: (ci.message_start_time, ci.chunk_start_offset))
        latest_end = None
        for chunk_index in chunks:
            if latest_end is not None and chunk_index.message_start_time < latest_end:
                return None
            latest_end = max(latest_end or 0, chunk_index.message_end_time)
        return chunks

    def _chunk_payloads(self, fh: Any, chunk_index: Any, wanted: dict[int, ChannelInfo], start_ns: int | None,
                        end_ns: int | None) -> list[tuple[ChannelInfo, int, memoryview]]:
        """The wanted messages of one chunk, sorted by (log time, position).

        The chunk is memory-mapped on its own (its pages leave the process when the last payload view into it
        is dropped), so neither the compressed bytes nor, for uncompressed chunks, the payloads are copied.
        """
        try:
            record, compression, uncompressed_size, records = self._map_chunk(fh, chunk_index)
            data = _decompress(compression, records, uncompressed_size)
            del record, records
            view = memoryview(data)
            found: list[tuple[int, int, ChannelInfo, memoryview]] = []
            pos, size = 0, len(view)
            while pos + 9 <= size:
                opcode, length = struct.unpack_from("<BQ", view, pos)
                body = pos + 9
                if opcode == 0x05:  # Message: channel id, sequence, log time, publish time, payload
                    channel_id, _, log_time, _ = struct.unpack_from("<HIQQ", view, body)
                    channel = wanted.get(channel_id)
                    if (channel is not None and (start_ns is None or log_time >= start_ns)
                            and (end_ns is None or log_time < end_ns)):
                        found.append((log_time, body, channel, view[body + 22:body + length]))
                pos = body + length
            if pos != size:
                raise ValueError(f"chunk records end at byte {pos} of {size}")
        except Exception as exc:
            raise InputError(f"{self.path}: corrupt MCAP chunk at byte {chunk_index.chunk_start_offset} "
                             f"({type(exc).__name__}: {exc})", code="mcap_corrupt") from None
        found.sort(key=lambda item: (item[0], item[1]))
        return [(channel, log_time, payload) for log_time, _, channel, payload in found]

    # ------------------------------------------------------------------------------------ decoding

    def decode(self, channel: ChannelInfo, payload: Any) -> Any:
        """Decode a message payload with the official ROS 2 or protobuf decoder.

        Raises:
            InputError: no decoder reads the channel's encodings, or the payload does not decode.
        """
        decoder = self._decoders.get(channel.id)
        if decoder is None:
            decoder = self._make_decoder(channel)
            self._decoders[channel.id] = decoder
        try:
            return decoder(bytes(payload))
        except Exception as exc:
            raise InputError(f"{channel.topic}: could not decode a {channel.schema_name} message "
                             f"({type(exc).__name__}: {exc})", code="mcap_bad_message") from None

    def _make_decoder(self, channel: ChannelInfo) -> Callable[[bytes], Any]:
        check_decodable(channel)
        if self._factories is None:
            from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
            from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

            self._factories = [Ros2DecoderFactory(), ProtobufDecoderFactory()]
        schema = self._schemas.get(channel.schema_id)
        for factory in self._factories:
            try:
                decoder = factory.decoder_for(channel.message_encoding, schema)
            except Exception as exc:
                raise InputError(f"{channel.topic}: the {channel.schema_name} schema does not parse "
                                 f"({type(exc).__name__}: {exc})", code="mcap_bad_schema") from None
            if decoder is not None:
                return decoder
        raise InputError(f"{channel.topic}: no decoder for {channel.schema_name} with message encoding "
                         f"{channel.message_encoding!r} and schema encoding {channel.schema_encoding!r}",
                         code="mcap_unsupported_schema")

    def topic_channels(self, topic: str) -> list[ChannelInfo]:
        """The channels (usually one) publishing ``topic``."""
        return [c for c in self.channels.values() if c.topic == topic]


def default_threads() -> int:
    """Half the usable cores, 1 to 4: on two busy cores a second decompression thread only adds contention."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(4, cores // 2))


def _prefetched(tasks: Iterator[Callable[[], list[Any]]], threads: int) -> Iterator[Any]:
    """Run ``tasks`` (each returns a list) at most ``threads`` ahead on a thread pool; yield their items in order."""
    if threads <= 1:
        for task in tasks:
            yield from task()
        return
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="mcap-chunks") as pool:
        pending: deque = deque()
        try:
            for task in tasks:
                pending.append(pool.submit(task))
                if len(pending) > threads:
                    yield from pending.popleft().result()
            while pending:
                yield from pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()


def _read_message_index(fd: int, offset: int) -> list[tuple[int, int]]:
    """``(log_time, offset in the chunk)`` entries of the MessageIndex record at ``offset`` (thread-safe pread)."""
    opcode, length = struct.unpack("<BQ", os.pread(fd, 9, offset))
    if opcode != 0x07:
        raise ValueError(f"expected a message index record at byte {offset}, found opcode 0x{opcode:02x}")
    body = os.pread(fd, length, offset + 9)
    (records_length,) = struct.unpack_from("<I", body, 2)
    if records_length % 16 or 6 + records_length > len(body):
        raise ValueError(f"malformed message index at byte {offset}")
    values = struct.unpack_from(f"<{records_length // 8}Q", body, 6)
    return list(zip(values[0::2], values[1::2]))


def _decompress(compression: str, records: memoryview, uncompressed_size: int) -> Any:
    """The records of a chunk decompressed (the view itself when the chunk is not compressed).

    (Decompressing only a prefix does not pay: python-zstandard's streaming decoders run 1.5-3x slower per
    byte than the one-shot call, which eats the saving on chunks of one or two images.)
    """
    if compression == "":
        return records
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(records, max_output_size=uncompressed_size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(records)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def check_decodable(channel: ChannelInfo) -> None:
    """Raise :class:`InputError` unless the channel's encodings are ones tgvo decodes."""
    if not channel.decodable:
        raise InputError(
            f"{channel.topic}: {channel.schema_name or 'schemaless'} messages with schema encoding "
            f"{channel.schema_encoding or 'none'!r} and message encoding {channel.message_encoding!r} are not "
            "supported (tgvo reads ROS 2 'ros2msg' schemas with 'cdr' messages and Foxglove 'protobuf')",
            code="mcap_unsupported_schema")
