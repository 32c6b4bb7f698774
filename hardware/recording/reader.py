"""Read a session MCAP back into a :class:`compliance.session.SessionRecording`, validating it.

The reader walks the file record by record (no summary needed), so the prefix of a crashed
session (``<path>.partial``, or any file cut short) reads as far as its last whole chunk and comes
back with ``complete=False``. Files that cannot be read raise :class:`RecordingError` naming the
file and the defect.
"""

from __future__ import annotations

import io
import json
import os
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from compliance.session import CameraStream, ChannelLayout, Phase, SessionKind, SessionMetadata, SessionRecording
from hardware.recording import messages as m
from hardware.recording.writer import CAMERA_PREFIX, EVENTS_TOPIC, STATE_TOPIC

_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_RECORD_HEADER = 9  # opcode (1) + length (8)


class RecordingError(ValueError):
    """A session file or recording that cannot be used, with the file and the defect named."""


@dataclass(frozen=True)
class TopicInfo:
    """One channel of an MCAP file: message counts and time span (s since session start)."""

    topic: str
    schema: str
    message_encoding: str
    message_count: int
    start_s: float | None
    end_s: float | None


@dataclass
class _Scan:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    metadata: dict[str, dict[str, str]]
    messages: list[Message]
    footer: bool
    truncated_at: int | None  # byte offset of the first incomplete record
    size: int


def _scan(path: Path, keep: set[str] | None) -> _Scan:
    """Read every whole record of ``path``; keep messages of topics in ``keep`` (all if None)."""
    size = path.stat().st_size  # FileNotFoundError names the path
    if size == 0:
        raise RecordingError(f"{path}: empty file (0 bytes), not an MCAP session")
    scan = _Scan({}, {}, {}, [], False, None, size)
    with open(path, "rb") as f:
        head = f.read(len(_MAGIC))
        if head != _MAGIC[: len(head)]:
            raise RecordingError(f"{path}: not an MCAP file (starts with {head!r}, expected the MCAP magic)")
        if len(head) < len(_MAGIC):
            raise RecordingError(f"{path}: truncated MCAP: {size} bytes, shorter than the magic")
        pos = len(_MAGIC)
        first = True
        wanted: set[int] = set()

        def take(rec: Any) -> None:
            if isinstance(rec, Schema):
                scan.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                scan.channels[rec.id] = rec
                if keep is None or rec.topic in keep or any(rec.topic.startswith(k) for k in keep if k.endswith("/")):
                    wanted.add(rec.id)
            elif isinstance(rec, Message):
                if rec.channel_id in wanted:
                    scan.messages.append(rec)

        while True:
            hdr = f.read(_RECORD_HEADER)
            if len(hdr) == 0:
                scan.truncated_at = pos  # ended between records without a footer
                break
            if len(hdr) < _RECORD_HEADER:
                scan.truncated_at = pos
                break
            opcode, length = struct.unpack("<BQ", hdr)
            if pos + _RECORD_HEADER + length > size:
                scan.truncated_at = pos
                break
            if first and opcode != Opcode.HEADER:
                raise RecordingError(f"{path}: not an MCAP file (first record has opcode {opcode:#x}, expected a header)")
            first = False
            if opcode in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.FOOTER):
                body = f.read(length)
                stream = ReadDataStream(io.BytesIO(body))
                try:
                    if opcode == Opcode.CHUNK:
                        for rec in breakup_chunk(Chunk.read(stream), validate_crc=True):
                            take(rec)
                    elif opcode == Opcode.MESSAGE:
                        take(Message.read(stream, length))
                    elif opcode == Opcode.SCHEMA:
                        take(Schema.read(stream))
                    elif opcode == Opcode.CHANNEL:
                        take(Channel.read(stream))
                    elif opcode == Opcode.METADATA:
                        rec = Metadata.read(stream)
                        scan.metadata[rec.name] = dict(rec.metadata)
                    else:
                        Footer.read(stream)
                        scan.footer = True
                except Exception as exc:  # corrupt bytes inside a whole record
                    raise RecordingError(
                        f"{path}: corrupt MCAP record (opcode {opcode:#x}) at byte {pos}: {type(exc).__name__}: {exc}"
                    ) from exc
                if scan.footer:
                    break
            else:
                f.seek(length, os.SEEK_CUR)
            pos += _RECORD_HEADER + length
    return scan


def _topic_of(scan: _Scan, msg: Message) -> str:
    return scan.channels[msg.channel_id].topic


def read_session(path: str | os.PathLike) -> SessionRecording:
    """Read and validate a session MCAP (or the ``.partial`` prefix of a crashed one).

    Returns aligned (N, width) float64 arrays by channel name, ``t`` (N,) s, camera streams (JPEG,
    decoded on demand), events ``(t, name, payload)`` and ``complete``: True only for a file that
    was closed with ``complete=True`` and is intact to its footer.

    Raises:
        RecordingError: empty file, not an MCAP, truncated before the session metadata or the first
            state block, foreign MCAP (no ``session``/``layout`` metadata or state channel), layout
            mismatch, non-monotonic time.
    """
    path = Path(path)
    scan = _scan(path, keep={STATE_TOPIC, EVENTS_TOPIC, CAMERA_PREFIX})
    truncated = scan.truncated_at is not None
    where = f"truncated MCAP: cut at byte {scan.truncated_at} of {scan.size}"

    if "session" not in scan.metadata:
        if truncated:
            raise RecordingError(f"{path}: {where}, before the 'session' metadata record")
        found = sorted(scan.metadata) or "none"
        raise RecordingError(f"{path}: foreign MCAP: no 'session' metadata record (metadata records: {found})")
    try:
        metadata = SessionMetadata.from_record(scan.metadata["session"])
    except Exception as exc:
        raise RecordingError(f"{path}: invalid 'session' metadata record: {type(exc).__name__}: {exc}") from exc
    if "layout" not in scan.metadata:
        if truncated:
            raise RecordingError(f"{path}: {where}, before the 'layout' metadata record")
        raise RecordingError(f"{path}: foreign MCAP: no 'layout' metadata record")
    try:
        layout = ChannelLayout.from_json(scan.metadata["layout"]["channels"])
    except Exception as exc:
        raise RecordingError(f"{path}: invalid 'layout' metadata record: {type(exc).__name__}: {exc}") from exc
    width = layout.width
    origin_ns = int(scan.metadata.get("recording", {}).get("time_origin_ns", "0") or 0)

    state_ch = [c for c in scan.channels.values() if c.topic == STATE_TOPIC]
    if state_ch:
        ch = state_ch[0]
        schema = scan.schemas.get(ch.schema_id)
        expected = m.StateBlock.DESCRIPTOR.full_name
        if schema is None or schema.name != expected or schema.encoding != "protobuf" or ch.message_encoding != "protobuf":
            found = f"{schema.name!r} ({schema.encoding})" if schema else "no schema"
            raise RecordingError(f"{path}: foreign MCAP: {STATE_TOPIC} has schema {found}, expected {expected!r} (protobuf)")
    elif not truncated:
        raise RecordingError(f"{path}: foreign MCAP: no {STATE_TOPIC} channel")

    ts: list[np.ndarray] = []
    blocks: list[np.ndarray] = []
    cams: dict[str, tuple[list[float], list[bytes]]] = {}
    events: list[tuple[float, str, dict[str, Any]]] = []
    n_rows = 0
    for msg in scan.messages:
        topic = _topic_of(scan, msg)
        if topic == STATE_TOPIC:
            try:
                b = m.StateBlock.FromString(msg.data)
            except Exception as exc:
                raise RecordingError(f"{path}: undecodable {STATE_TOPIC} message at log time {msg.log_time} ns: {exc}") from exc
            t_b = np.asarray(b.t, dtype=np.float64)
            when = f"block of samples {b.first_index}..{b.first_index + b.rows - 1}"
            if b.width != width:
                raise RecordingError(
                    f"{path}: layout mismatch: {when} has width {b.width}, layout width is {width}"
                )
            if b.first_index != n_rows:
                raise RecordingError(f"{path}: {when} follows sample {n_rows - 1}: blocks missing or repeated")
            if t_b.shape[0] != b.rows or len(b.samples) != b.rows * width * 8:
                raise RecordingError(
                    f"{path}: layout mismatch: {when} holds {t_b.shape[0]} times and {len(b.samples)} bytes, "
                    f"expected {b.rows} times and {b.rows * width * 8} bytes ({b.rows} x {width} float64)"
                )
            ts.append(t_b)
            blocks.append(np.frombuffer(b.samples, dtype="<f8").reshape(b.rows, width))
            n_rows += b.rows
        elif topic == EVENTS_TOPIC:
            e = m.Event.FromString(msg.data)
            events.append(((msg.log_time - origin_ns) / 1e9, e.name, json.loads(e.payload_json or "{}")))
        elif topic.startswith(CAMERA_PREFIX):
            img = m.CompressedImage.FromString(msg.data)
            tl, jl = cams.setdefault(topic[len(CAMERA_PREFIX):], ([], []))
            tl.append((msg.log_time - origin_ns) / 1e9)
            jl.append(bytes(img.data))

    if not blocks:
        if truncated:
            raise RecordingError(f"{path}: {where}, before the first complete state block")
        # A closed session of zero cycles is valid but empty.
    t = np.concatenate(ts) if ts else np.zeros(0)
    samples = np.concatenate(blocks) if blocks else np.zeros((0, width))
    if t.size > 1:
        bad = np.flatnonzero(~(np.diff(t) > 0))
        if bad.size:
            i = int(bad[0]) + 1
            raise RecordingError(
                f"{path}: non-monotonic time: t[{i}] = {float(t[i])!r} s is not after t[{i - 1}] = {float(t[i - 1])!r} s"
            )
    channels = {name: np.ascontiguousarray(samples[:, s]) for name, s in layout.slices().items()}

    end = scan.metadata.get("session_end")
    complete = bool(end) and end.get("complete") == "true" and scan.footer and not truncated
    cameras = {}
    for name, (tl, jl) in cams.items():
        order = np.argsort(np.asarray(tl), kind="stable")
        cameras[name] = CameraStream(t=np.asarray(tl)[order], jpeg=[jl[i] for i in order])
    events.sort(key=lambda e: e[0])
    return SessionRecording(
        metadata=metadata, t=t, channels=channels, cameras=cameras, complete=complete, events=events
    )


def validate_recording(rec: SessionRecording, required_channels: Mapping[str, int] | Iterable[str]) -> None:
    """Check that ``rec`` holds every required channel with shape (N, width) and a valid time axis.

    ``required_channels`` maps channel name -> width (names alone check presence and row count).
    Raises :class:`RecordingError` naming the session, channel, expected and found shape.
    """
    sid = rec.spec.session_id
    n = rec.n_samples
    if rec.t.ndim != 1:
        raise RecordingError(f"session {sid}: t: expected shape (N,), found {rec.t.shape}")
    if n > 1 and not np.all(np.diff(rec.t) > 0):
        i = int(np.flatnonzero(~(np.diff(rec.t) > 0))[0]) + 1
        raise RecordingError(f"session {sid}: non-monotonic time at sample {i}: {float(rec.t[i])!r} s after {float(rec.t[i - 1])!r} s")
    req = dict(required_channels) if isinstance(required_channels, Mapping) else {k: None for k in required_channels}
    for name, w in req.items():
        expected = (n, w) if w is not None else (n, "*")
        if name not in rec.channels:
            raise RecordingError(
                f"session {sid}: missing channel {name!r} (expected shape {expected}); recorded: {sorted(rec.channels)}"
            )
        a = rec.channels[name]
        if a.ndim != 2 or a.shape[0] != n or (w is not None and a.shape[1] != w):
            raise RecordingError(f"session {sid}: channel {name!r}: expected shape {expected}, found {a.shape}")
        if a.dtype != np.float64:
            raise RecordingError(f"session {sid}: channel {name!r}: expected dtype float64, found {a.dtype}")


def list_topics(path: str | os.PathLike) -> list[TopicInfo]:
    """Channels of any MCAP file (complete or a prefix), sorted by topic, with message counts and
    time spans in s since session start (log time minus the session's time origin)."""
    path = Path(path)
    scan = _scan(path, keep=None)
    origin_ns = int(scan.metadata.get("recording", {}).get("time_origin_ns", "0") or 0)
    counts: dict[int, int] = {}
    first: dict[int, int] = {}
    last: dict[int, int] = {}
    for msg in scan.messages:
        c = msg.channel_id
        counts[c] = counts.get(c, 0) + 1
        first[c] = min(first.get(c, msg.log_time), msg.log_time)
        last[c] = max(last.get(c, msg.log_time), msg.log_time)
    out = []
    for cid, ch in scan.channels.items():
        schema = scan.schemas.get(ch.schema_id)
        out.append(
            TopicInfo(
                topic=ch.topic,
                schema=schema.name if schema else "",
                message_encoding=ch.message_encoding,
                message_count=counts.get(cid, 0),
                start_s=(first[cid] - origin_ns) / 1e9 if cid in first else None,
                end_s=(last[cid] - origin_ns) / 1e9 if cid in last else None,
            )
        )
    return sorted(out, key=lambda x: x.topic)


#: Name of the event a simulated demonstration ends its file with (see :func:`demonstration_result`).
DEMONSTRATION_RESULT_EVENT = "demonstration_result"
_INK_MARKS = ("left", "right")  # column order of truth.ink_remaining


def demonstration_result(rec: SessionRecording) -> dict[str, Any] | None:
    """The demonstration's own outcome: how its wiping ended and what it removed.

    Returns the payload of the recording's last ``demonstration_result`` event (written by the
    simulated rig: ``ended_by`` ``"clean"``/``"time_limit"``, ``wiping_start_s``, ``wiping_s``,
    ``duration_s`` (s), ``instructed_removal``/``other_removal`` (ink-grid fraction removed,
    0..1), ``ink_remaining`` by mark, ...). Recordings without that event are summarised from
    their channels instead (``ended_by`` ``"unknown"``; removals only where the
    ``truth.ink_remaining`` channel exists, else None). Returns None for other session kinds.
    """
    if rec.spec.kind is not SessionKind.DEMONSTRATION:
        return None
    for _, name, payload in reversed(rec.events):
        if name == DEMONSTRATION_RESULT_EVENT:
            return dict(payload, source="event")
    referent = rec.spec.referent
    t = rec.t
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    wiping = rec.channels["phase"][:, 0] == Phase.WIPING if "phase" in rec.channels else np.zeros(t.shape, bool)
    out: dict[str, Any] = {
        "referent": referent,
        "manner": rec.spec.manner,
        "ended_by": "unknown",
        "wiping_start_s": float(t[wiping][0] - t[0]) if wiping.any() else None,
        "wiping_s": float(wiping.sum() * dt),
        "duration_s": float(t.size * dt),
        "ink_remaining": None,
        "instructed_removal": None,
        "other_removal": None,
        "source": "channels",
    }
    ink = rec.channels.get("truth.ink_remaining")
    if ink is not None and ink.shape[0] and referent in _INK_MARKS:
        left = {name: float(ink[-1, i]) for i, name in enumerate(_INK_MARKS)}
        other = [name for name in _INK_MARKS if name != referent]
        out["ink_remaining"] = left
        out["instructed_removal"] = 1.0 - left[referent]
        out["other_removal"] = float(np.mean([1.0 - left[name] for name in other]))
    return out
