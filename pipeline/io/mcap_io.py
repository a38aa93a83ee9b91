"""Typed MCAP artefact writer and validating reader.

Every artefact is an MCAP file with protobuf channels (schemas embedded as ``FileDescriptorSet`` so Foxglove and
Rerun decode them without our code), zstd-compressed chunks, and metadata records:

* ``gsplatvnm.artefact``: stage, config (canonical JSON), code version, input digests, library versions;
* ``sidecar.<name>``: a large blob stored next to the MCAP (``path`` relative to the MCAP's folder, ``sha256``,
  ``bytes``, ``media_type``).

Readers validate on open: a file inside a published cache entry must match its manifest (size and sha256, see
:mod:`pipeline.core.integrity`); the file must be a complete MCAP whose summary CRC and data-section CRC hold;
the required topics must be present with the expected schema names. Messages are read with chunk CRCs checked.
Any failure, whatever the decoder raised (zstd, lz4, CRC, protobuf, a damaged record), is one
:class:`~pipeline.errors.InputError` that names the file and topic.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any, TypeVar

from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.reader import McapReader as _RawReader
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pipeline.core.hashing import sha256_file
from pipeline.core.integrity import check_path
from pipeline.errors import InputError
from pipeline.io.schemas import file_descriptor_set, message_class

M = TypeVar("M", bound=Message)

ARTEFACT_METADATA = "gsplatvnm.artefact"
SIDECAR_PREFIX = "sidecar."
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4 + 8  # footer record (opcode, length, 2 offsets, crc) + closing magic
_DATA_END_BYTES = 1 + 8 + 4  # DataEnd record: opcode, length, data-section crc
_OP_FOOTER, _OP_DATA_END = 0x02, 0x0F


def timestamp(t_ns: int) -> Timestamp:
    """A ``google.protobuf.Timestamp`` from integer nanoseconds."""
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def timestamp_ns(ts: Timestamp) -> int:
    """Integer nanoseconds of a ``google.protobuf.Timestamp`` (inverse of :func:`timestamp`)."""
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def seconds_to_ns(t: float) -> int:
    return int(round(t * 1e9))


class McapWriter:
    """Write protobuf messages to an MCAP file, registering schemas and channels on first use.

    Args:
        path: output file.
        metadata: the ``gsplatvnm.artefact`` record (string values; dicts are JSON-encoded).
        chunk_size: bytes per zstd chunk.
    """

    def __init__(self, path: Path, metadata: Mapping[str, Any] | None = None, chunk_size: int = 1 << 20) -> None:
        self.path = Path(path)
        self._f: IO[bytes] = open(self.path, "wb")
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_crcs=True,
                         enable_data_crcs=True)
        self._w.start(profile="", library="gsplatvnm")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._closed = False
        if metadata:
            self.add_metadata(ARTEFACT_METADATA, metadata)

    def declare(self, topic: str, descriptor: Any) -> None:
        """Register a topic's channel (and schema) before, or without, any message on it."""
        name = descriptor.full_name
        if topic not in self._channels:
            if name not in self._schemas:
                self._schemas[name] = self._w.register_schema(
                    name=name, encoding="protobuf", data=file_descriptor_set(descriptor)
                )
            cid = self._w.register_channel(topic=topic, message_encoding="protobuf", schema_id=self._schemas[name])
            self._channels[topic] = (cid, name)

    def write(self, topic: str, msg: Message, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one message. A topic keeps the schema of its first message.

        Raises:
            TypeError: a later message on ``topic`` has another schema.
        """
        name = msg.DESCRIPTOR.full_name
        if topic not in self._channels:
            if name not in self._schemas:
                self._schemas[name] = self._w.register_schema(
                    name=name, encoding="protobuf", data=file_descriptor_set(msg.DESCRIPTOR)
                )
            cid = self._w.register_channel(topic=topic, message_encoding="protobuf", schema_id=self._schemas[name])
            self._channels[topic] = (cid, name)
        cid, expected = self._channels[topic]
        if expected != name:
            raise TypeError(f"{self.path}: topic {topic!r} carries {expected}, not {name}")
        self._w.add_message(
            channel_id=cid,
            log_time=log_time_ns,
            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
            data=msg.SerializeToString(deterministic=True),
        )

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """A metadata record; non-string values are JSON-encoded canonically."""
        enc = {
            k: v if isinstance(v, str) else json.dumps(v, sort_keys=True, separators=(",", ":"))
            for k, v in data.items()
        }
        self._w.add_metadata(name, enc)

    def add_sidecar(self, name: str, path: Path, media_type: str = "application/octet-stream") -> str:
        """Reference a blob stored next to the MCAP by sha256. Returns the digest.

        Raises:
            ValueError: the sidecar is not inside the MCAP's folder.
        """
        path = Path(path)
        rel = path.resolve().relative_to(self.path.parent.resolve()).as_posix()
        digest = sha256_file(path)
        self.add_metadata(
            SIDECAR_PREFIX + name,
            {"path": rel, "sha256": digest, "bytes": str(path.stat().st_size), "media_type": media_type},
        )
        return digest

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream", t_ns: int = 0) -> None:
        """Embed a blob as an MCAP attachment (only where a self-contained file matters)."""
        self._w.add_attachment(create_time=t_ns, log_time=t_ns, name=name, media_type=media_type, data=data)

    def close(self) -> None:
        if not self._closed:
            self._w.finish()
            self._f.flush()
            self._f.close()
            self._closed = True

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        if et is None:
            self.close()
        else:  # leave no half-written file behind
            self._f.close()
            self.path.unlink(missing_ok=True)
            self._closed = True


class McapReader:
    """Open and validate an MCAP artefact.

    Args:
        path: the MCAP file.
        expect: required ``{topic: schema name}``; each must be present with that schema.

    Raises:
        InputError: unreadable, truncated or corrupt file; a required topic missing; a schema not as expected.
    """

    def __init__(self, path: Path, expect: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: file not found")
        why = check_path(self.path)
        if why is not None:
            raise InputError(f"{self.path}: corrupt cache entry: {why} (`pipeline verify --repair` quarantines it)")
        self._f: IO[bytes] = open(self.path, "rb")
        try:
            _check_crcs(self._f)
            self._r: _RawReader = make_reader(self._f, validate_crcs=True)
            summary = self._r.get_summary()
        except Exception as e:  # noqa: BLE001 - whatever the decoder raised: one line naming the file
            self._f.close()
            raise InputError(f"{self.path}: truncated or corrupt MCAP ({_why(e)})") from None
        if summary is None:
            self._f.close()
            raise InputError(f"{self.path}: truncated or incomplete MCAP (no summary section)")
        self.summary = summary
        self.topics: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        stats = summary.statistics
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            self.topics[ch.topic] = schema.name if schema else ""
            self.counts[ch.topic] = int(stats.channel_message_counts.get(cid, 0)) if stats else 0
        for topic, schema_name in (expect or {}).items():
            if topic not in self.topics:
                self.close()
                raise InputError(f"{self.path}: required topic '{topic}' is missing")
            if self.topics[topic] != schema_name:
                got = self.topics[topic]
                self.close()
                raise InputError(f"{self.path}: topic '{topic}' has schema '{got}', expected '{schema_name}'")

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> McapReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def messages(self, topic: str) -> Iterator[tuple[int, Message]]:
        """Decoded messages of one topic in log-time order: ``(log_time_ns, message)``.

        Raises:
            InputError: the topic is absent or a chunk/message cannot be decoded.
        """
        if topic not in self.topics:
            raise InputError(f"{self.path}: required topic '{topic}' is missing")
        cls = message_class(self.topics[topic])
        try:
            for _schema, _ch, m in self._r.iter_messages(topics=[topic], log_time_order=True):
                msg = cls()
                msg.ParseFromString(m.data)
                yield m.log_time, msg
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 - zstd/lz4, CRC, protobuf, a damaged record: one line
            raise InputError(f"{self.path}: topic '{topic}': corrupt data ({_why(e)})") from None

    def merged(self, topics: list[str]) -> Iterator[tuple[int, str, Message]]:
        """Decoded messages of several topics in one log-time order: ``(log_time_ns, topic, message)``.

        Raises:
            InputError: a topic is absent or a chunk/message cannot be decoded.
        """
        for topic in topics:
            if topic not in self.topics:
                raise InputError(f"{self.path}: required topic '{topic}' is missing")
        classes = {t: message_class(self.topics[t]) for t in topics}
        topic = ""
        try:
            for _schema, ch, m in self._r.iter_messages(topics=list(topics), log_time_order=True):
                topic = ch.topic
                msg = classes[topic]()
                msg.ParseFromString(m.data)
                yield m.log_time, topic, msg
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 - zstd/lz4, CRC, protobuf, a damaged record: one line
            raise InputError(f"{self.path}: topic '{topic or topics[0]}': corrupt data ({_why(e)})") from None

    def read_all(self, topic: str, cls: type[M]) -> list[M]:
        """All messages of a topic as a list, checked to be of class ``cls``."""
        out: list[M] = []
        for _, msg in self.messages(topic):
            if not isinstance(msg, cls):
                raise InputError(f"{self.path}: topic '{topic}' is not {cls.DESCRIPTOR.full_name}")
            out.append(msg)
        return out

    def first(self, topic: str, cls: type[M]) -> M:
        """The first message of a topic. Raises InputError when the topic is empty."""
        for msg in self.read_all(topic, cls):
            return msg
        raise InputError(f"{self.path}: topic '{topic}' has no messages")

    def metadata(self) -> dict[str, dict[str, str]]:
        """All metadata records by name."""
        try:
            return {rec.name: dict(rec.metadata) for rec in self._r.iter_metadata()}
        except Exception as e:  # noqa: BLE001 - one line naming the file
            raise InputError(f"{self.path}: corrupt metadata ({_why(e)})") from None

    def artefact_info(self) -> dict[str, Any]:
        """The decoded ``gsplatvnm.artefact`` record (JSON values decoded)."""
        return self.decoded_metadata(ARTEFACT_METADATA)

    def decoded_metadata(self, name: str) -> dict[str, Any]:
        """The metadata record ``name`` with its JSON-encoded values decoded (plain strings stay strings; ``{}``
        when the record is absent)."""
        raw = self.metadata().get(name, {})
        out: dict[str, Any] = {}
        for k, v in raw.items():
            try:
                out[k] = json.loads(v)
            except json.JSONDecodeError:
                out[k] = v
        return out

    def sidecars(self) -> dict[str, dict[str, str]]:
        return {k[len(SIDECAR_PREFIX):]: v for k, v in self.metadata().items() if k.startswith(SIDECAR_PREFIX)}

    def sidecar(self, name: str, verify: bool = True) -> Path:
        """Path of a sidecar blob, checked against its recorded sha256.

        Raises:
            InputError: no such sidecar, the file is missing, or its hash differs.
        """
        rec = self.sidecars().get(name)
        if rec is None:
            raise InputError(f"{self.path}: no sidecar named '{name}'")
        p = self.path.parent / rec["path"]
        if not p.is_file():
            raise InputError(f"{self.path}: sidecar '{name}' file {p} is missing")
        if verify and sha256_file(p) != rec["sha256"]:
            raise InputError(f"{self.path}: sidecar '{name}' ({p}) does not match its sha256")
        return p

    def verify_sidecars(self, missing_ok: bool = False) -> None:
        """Check every sidecar file against the sha256 its metadata record gives.

        Args:
            missing_ok: skip sidecars whose file is absent (an MCAP copied alone, e.g. a golden copy, is still
                compared by the digests it records).

        Raises:
            InputError: a sidecar changed, or missing unless ``missing_ok`` (named).
        """
        for name, rec in sorted(self.sidecars().items()):
            if missing_ok and not (self.path.parent / rec["path"]).is_file():
                continue
            self.sidecar(name, verify=True)

    def attachments(self) -> dict[str, bytes]:
        try:
            return {a.name: a.data for a in self._r.iter_attachments()}
        except Exception as e:  # noqa: BLE001 - one line naming the file
            raise InputError(f"{self.path}: corrupt attachment ({_why(e)})") from None


def _why(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _check_crcs(f: IO[bytes]) -> None:
    """Check the footer's summary CRC and the DataEnd record's data-section CRC (where written, i.e. non-zero).

    Chunk CRCs only cover the messages; these two cover everything else (schemas, channels, indexes, statistics,
    metadata records with the sidecar digests). Raises ValueError on a mismatch or a malformed tail.
    """
    f.seek(0, 2)
    size = f.tell()
    if size < 8 + _FOOTER_BYTES:
        raise ValueError(f"{size} B is too short for an MCAP file")
    footer_at = size - _FOOTER_BYTES
    f.seek(footer_at)
    tail = f.read(_FOOTER_BYTES)
    if tail[0] != _OP_FOOTER:
        raise ValueError("no footer record at the end of the file")
    summary_start, _offsets, summary_crc = struct.unpack_from("<QQI", tail, 9)
    if not 8 <= summary_start <= footer_at and summary_start != 0:
        raise ValueError(f"footer points at summary offset {summary_start} outside the file")
    crc_end = footer_at + 1 + 8 + 8 + 8  # up to and including summary_offset_start
    if summary_crc != 0 and summary_start != 0:
        f.seek(summary_start)
        if zlib.crc32(f.read(crc_end - summary_start)) != summary_crc:
            raise ValueError("summary section CRC mismatch")
    data_end_at = (summary_start if summary_start else footer_at) - _DATA_END_BYTES
    if data_end_at < 8:
        raise ValueError("no DataEnd record")
    f.seek(data_end_at)
    rec = f.read(_DATA_END_BYTES)
    if rec[0] != _OP_DATA_END:
        raise ValueError("no DataEnd record before the summary section")
    (data_crc,) = struct.unpack_from("<I", rec, 9)
    if data_crc != 0:
        f.seek(0)
        crc, left = 0, data_end_at
        while left > 0:
            block = f.read(min(left, 1 << 20))
            if not block:
                raise ValueError("file ends inside the data section")
            crc = zlib.crc32(block, crc)
            left -= len(block)
        if crc != data_crc:
            raise ValueError("data section CRC mismatch")
    f.seek(0)
