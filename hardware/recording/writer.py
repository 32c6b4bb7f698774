"""Streaming MCAP writer for one recording session (a :class:`hardware.rig.SessionSink`).

The file is written while the session runs, to ``<path>.partial``; small chunks are flushed to the
operating system every ``flush_interval_s`` of session time, so a crashed process leaves a valid
MCAP prefix (no summary, no ``session_end`` record). ``close(complete=True)`` writes the
``session_end`` record and the summary, fsyncs and renames to ``<path>`` atomically;
``close(complete=False)`` does the same with ``session_end.complete = "false"`` (an aborted session).

Lossless 1 kHz state goes into ``/state/block`` messages (``compliance.StateBlock``); decimated
Foxglove views of the same samples (poses, joint states, transforms, wrenches, phase) are written
for visualisation only. Topics and schemas are documented in this package's README.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import struct
from pathlib import Path
from typing import Any

import mcap
import numpy as np
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from compliance.session import ChannelLayout, Phase, SessionMetadata
from hardware.recording import messages as m

#: MCAP header profile and library of every session file.
PROFILE = "free-compliance.session"
FORMAT_VERSION = "1"

STATE_TOPIC = "/state/block"
EVENTS_TOPIC = "/events"
PHASE_TOPIC = "/phase"
TF_TOPIC = "/tf"
CAMERA_PREFIX = "/camera/"

JOINT_NAMES = tuple(f"fr3_joint{i}" for i in range(1, 8))
_ARMS = ("leader", "follower")
_CAMERA_NAME = re.compile(r"^[A-Za-z0-9_]+$")


def time_origin_ns(created_at: str) -> int:
    """Log-time epoch (ns since Unix epoch) of a session: its ``created_at`` ISO time, else 0."""
    if not created_at:
        return 0
    try:
        when = _dt.datetime.fromisoformat(created_at)
    except ValueError:
        return 0
    if when.tzinfo is None:
        when = when.replace(tzinfo=_dt.UTC)
    return int(round(when.timestamp() * 1e6)) * 1000


def channel_topic(name: str) -> str:
    """Visualisation topic of a channel: ``follower.pose`` -> ``/follower/tcp_pose``,
    otherwise dots become slashes (``truth.contact_wrench`` -> ``/truth/contact_wrench``)."""
    if name in ("leader.pose", "follower.pose"):
        return f"/{name.split('.')[0]}/tcp_pose"
    return "/" + name.replace(".", "/")


_MESSAGE_RECORD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log and publish time
_MESSAGE_OPCODE = 0x05


def _message_adder(writer: Writer):
    """``add_message`` of a chunked mcap ``Writer``. For mcap 1.6, a closure doing the same on the
    writer's own state (statistics, the chunk's message index, the record bytes) in a few Python
    calls: about 1 us per message instead of 5, byte-identical files. Other versions, or internals
    that differ, get the library's method."""
    try:
        stats = writer._Writer__statistics
        cb = writer._Writer__chunk_builder
        maybe_finalize = writer._Writer__maybe_finalize_chunk
        rb = cb.record_writer
        rb._buffer, cb.message_indices, cb.num_messages, stats.channel_message_counts  # noqa: B018
    except AttributeError:
        cb = None
    if cb is None or not mcap.__version__.startswith("1.6."):
        return writer.add_message
    indices = cb.message_indices
    pack = _MESSAGE_RECORD.pack
    counts = stats.channel_message_counts

    def add_message(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        if stats.message_count == 0:
            stats.message_start_time = log_time
        else:
            stats.message_start_time = min(log_time, stats.message_start_time)
        stats.message_end_time = max(log_time, stats.message_end_time)
        counts[channel_id] += 1
        stats.message_count += 1
        if cb.num_messages == 0:
            cb.message_start_time = log_time
        else:
            cb.message_start_time = min(cb.message_start_time, log_time)
        cb.message_end_time = max(cb.message_end_time, log_time)
        index = indices.get(channel_id)
        if not index:
            index = indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        buf = rb._buffer
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(pack(_MESSAGE_OPCODE, 22 + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        maybe_finalize()

    return add_message


class McapSessionWriter:
    """Writes one session MCAP while the session runs. Create with :meth:`open`.

    Parameters (keyword arguments of :meth:`open`):
        block_cycles: control cycles per ``/state/block`` message (default 20, i.e. 20 ms at 1 kHz).
        viz_hz: rate (Hz) of the Foxglove visualisation messages (default 50: smooth plots at half
            the cost of 100 Hz per cycle; the 1 kHz data are in the state blocks).
        flush_interval_s: session time between flushes of a finished chunk to the OS (s).
        chunk_size: MCAP chunk size bound (bytes) between flushes.
        compression: ``"lz4"`` (default), ``"zstd"`` or ``"none"`` (chunk compression). The 1 kHz float
            blocks compress poorly (zstd 1.29x, lz4 1.15x on a demonstration) and zstd costs about
            7 us per cycle on the control thread against lz4's 0.8 us.
        jpeg_quality: JPEG quality (1..100) of camera frames.
    """

    def __init__(self, *_: Any, **__: Any) -> None:
        raise TypeError("use McapSessionWriter.open(path, metadata, layout)")

    @classmethod
    def open(
        cls,
        path: str | os.PathLike,
        metadata: SessionMetadata,
        layout: ChannelLayout,
        *,
        block_cycles: int = 20,
        viz_hz: float = 50.0,
        flush_interval_s: float = 0.25,
        chunk_size: int = 256 * 1024,
        compression: str = "lz4",
        jpeg_quality: int = 90,
    ) -> McapSessionWriter:
        """Start ``<path>.partial`` and write the header and the session/layout metadata."""
        if not isinstance(metadata, SessionMetadata):
            raise TypeError(f"metadata: expected SessionMetadata, found {type(metadata).__name__}")
        if not isinstance(layout, ChannelLayout):
            raise TypeError(f"layout: expected ChannelLayout, found {type(layout).__name__}")
        if layout.width < 1:
            raise ValueError(f"layout: expected at least one channel of width >= 1, found {layout.channels}")
        names = [n for n, _ in layout.channels]
        if len(set(names)) != len(names):
            raise ValueError(f"layout: duplicate channel names in {names}")
        if block_cycles < 1:
            raise ValueError(f"block_cycles: expected >= 1, found {block_cycles}")
        if not viz_hz > 0:
            raise ValueError(f"viz_hz: expected > 0, found {viz_hz}")
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s: expected > 0, found {flush_interval_s}")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality: expected 1..100, found {jpeg_quality}")
        codecs = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in codecs:
            raise ValueError(f"compression: expected one of {sorted(codecs)}, found {compression!r}")

        self = object.__new__(cls)
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + ".partial")
        self.metadata = metadata
        self.layout = layout
        self._width = layout.width
        self._shape = (self._width,)
        self._block_cycles = int(block_cycles)
        self._viz_every = max(1, int(round(metadata.control_hz / viz_hz)))
        self._flush_interval = float(flush_interval_s)
        self._jpeg_quality = int(jpeg_quality)
        self._origin_ns = time_origin_ns(metadata.created_at)

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.partial_path, "wb")
        self._mcap = Writer(
            self._file,
            chunk_size=int(chunk_size),
            compression=codecs[compression],
            enable_crcs=True,
        )
        self._mcap.start(profile=PROFILE, library=f"free-compliance/{metadata.software_version}")
        self._add = _message_adder(self._mcap)
        self._mcap.add_metadata("session", metadata.to_record())
        self._mcap.add_metadata(
            "layout",
            {"channels": layout.to_json(), "width": str(self._width), "dtype": "<f8"},
        )
        self._mcap.add_metadata(
            "recording",
            {
                "format_version": FORMAT_VERSION,
                "state_topic": STATE_TOPIC,
                "block_cycles": str(self._block_cycles),
                "viz_hz": repr(metadata.control_hz / self._viz_every),
                "time_origin_ns": str(self._origin_ns),
            },
        )

        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._state_ch = self._channel(STATE_TOPIC, m.StateBlock)
        self._events_ch = self._channel(EVENTS_TOPIC, m.Event)
        self._setup_viz()

        self._buf = np.empty((self._block_cycles, self._width), dtype="<f8")
        self._buf_rows = list(self._buf)  # row views, made once
        self._tbuf = np.empty(self._block_cycles, dtype=np.float64)
        self._rows = 0
        self._n = 0  # samples written
        self._last_t = -np.inf
        self._next_flush_t = -np.inf
        self._frames: dict[str, int] = {}
        self._n_events = 0
        self._closed = False
        self._mcap.flush()
        self._file.flush()
        return self

    # -- channels -------------------------------------------------------------------------------
    def _channel(self, topic: str, cls_: Any) -> int:
        name = cls_.DESCRIPTOR.full_name
        if name not in self._schemas:
            self._schemas[name] = self._mcap.register_schema(
                name=name, encoding="protobuf", data=m.file_descriptor_set(cls_)
            )
        cid = self._mcap.register_channel(topic=topic, message_encoding="protobuf", schema_id=self._schemas[name])
        self._channels[topic] = cid
        return cid

    def _setup_viz(self) -> None:
        # One message object per view channel, built once and refilled every view cycle: protobuf
        # construction and the frame-id strings cost more than the field writes.
        sl = self.layout.slices()
        widths = dict(self.layout.channels)
        self._viz: list[tuple[int, Any, Any]] = []  # (channel id, message, fill(values, sec, nanos))
        for name, w in self.layout.channels:
            frame = "leader_base" if name.startswith("leader.") else "follower_base"
            if name.endswith("pose") and w == 7:
                msg = m.PoseInFrame(frame_id=frame)
                self._viz.append((self._channel(channel_topic(name), m.PoseInFrame), msg, _pose_filler(msg, sl[name])))
            elif name.endswith("wrench") and w == 6:
                msg = m.Wrench(frame_id=frame)
                self._viz.append((self._channel(channel_topic(name), m.Wrench), msg, _wrench_filler(msg, sl[name])))
        for arm in _ARMS:
            keys = [f"{arm}.{k}" for k in ("q", "dq", "tau_J", "tau_cmd")]
            if all(widths.get(k) == 7 for k in keys):
                cid = self._channel(f"/{arm}/joint_states", m.JointState)
                msg = m.JointState(name=JOINT_NAMES)
                self._viz.append((cid, msg, _joints_filler(msg, tuple(sl[k] for k in keys))))
        tf_arms = [arm for arm in _ARMS if widths.get(f"{arm}.pose") == 7]
        if tf_arms:
            msg = m.FrameTransforms()
            trs = [msg.transforms.add(parent_frame_id=f"{arm}_base", child_frame_id=f"{arm}_tcp") for arm in tf_arms]
            fills = [_transform_filler(tr, sl[f"{arm}.pose"]) for tr, arm in zip(trs, tf_arms)]

            def fill_tf(values: list, sec: int, nanos: int, fills=fills) -> None:
                for f in fills:
                    f(values, sec, nanos)

            self._viz.append((self._channel(TF_TOPIC, m.FrameTransforms), msg, fill_tf))
        self._phase_slice = sl["phase"].start if widths.get("phase") == 1 else None
        self._phase_ch = self._channel(PHASE_TOPIC, m.PhaseChange) if self._phase_slice is not None else None
        self._last_phase: float | None = None

    # -- SessionSink ----------------------------------------------------------------------------
    def write_state(self, t: float, sample: np.ndarray) -> None:
        """One control cycle at session time ``t`` (s, strictly increasing); ``sample`` (width,) float."""
        if self._closed:
            raise RuntimeError(f"{self.path}: write_state after close")
        if not t > self._last_t:
            raise ValueError(f"t: expected > previous sample time {self._last_t!r}, found {t!r}")
        if type(sample) is not np.ndarray or sample.shape != self._shape:
            sample = np.asarray(sample, dtype=np.float64)
            if sample.shape != self._shape:
                raise ValueError(f"sample: expected shape {self._shape} (layout width), found {sample.shape}")
        r = self._rows
        row = self._buf_rows[r]
        row[...] = sample
        self._tbuf[r] = t
        self._last_t = t
        self._rows = r + 1
        n = self._n
        self._n = n + 1
        if n % self._viz_every == 0:
            self._write_viz(t, row)
        if self._phase_slice is not None:
            ph = row.item(self._phase_slice)
            if ph != self._last_phase:
                self._write_phase(t, ph)
        if r + 1 == self._block_cycles:
            self._write_block()
            if t >= self._next_flush_t:
                self._mcap.flush()
                self._next_flush_t = t + self._flush_interval

    def write_frame(self, camera: str, t: float, rgb: np.ndarray) -> None:
        """One RGB uint8 (H, W, 3) frame of ``camera`` at session time ``t`` (s), stored as JPEG."""
        if self._closed:
            raise RuntimeError(f"{self.path}: write_frame after close")
        if not isinstance(camera, str) or not _CAMERA_NAME.match(camera):
            raise ValueError(f"camera: expected a name of letters, digits and '_', found {camera!r}")
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb: expected uint8 (H, W, 3), found {rgb.dtype} {rgb.shape}")
        import cv2

        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, self._jpeg_quality])
        if not ok:
            raise RuntimeError(f"camera {camera}: JPEG encoding failed for a {rgb.shape} frame")
        topic = CAMERA_PREFIX + camera
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channel(topic, m.CompressedImage)
        msg = m.CompressedImage(frame_id=camera, format="jpeg", data=jpeg.tobytes())
        ns = self._ns(t)
        _stamp(msg.timestamp, ns)
        self._add(cid, ns, msg.SerializeToString(), ns, self._frames.get(camera, 0))
        self._frames[camera] = self._frames.get(camera, 0) + 1

    def write_event(self, t: float, name: str, payload: dict) -> None:
        """A discrete event at session time ``t`` (s); ``payload`` must be JSON-serialisable."""
        if self._closed:
            raise RuntimeError(f"{self.path}: write_event after close")
        if not isinstance(name, str) or not name:
            raise ValueError(f"name: expected a non-empty string, found {name!r}")
        if not isinstance(payload, dict):
            raise ValueError(f"payload: expected a dict, found {type(payload).__name__}")
        msg = m.Event(name=name, payload_json=json.dumps(payload, sort_keys=True))
        ns = self._ns(t)
        _stamp(msg.timestamp, ns)
        self._add(self._events_ch, ns, msg.SerializeToString(), ns, self._n_events)
        self._n_events += 1

    # -- internals ------------------------------------------------------------------------------
    def _ns(self, t: float) -> int:
        return self._origin_ns + int(round(t * 1e9))

    def _write_block(self) -> None:
        rows = self._rows
        first = self._n - rows
        msg = m.StateBlock(
            first_index=first,
            width=self._width,
            rows=rows,
            t=self._tbuf[:rows].tolist(),
            samples=self._buf[:rows].tobytes(),
        )
        _stamp(msg.timestamp, self._ns(self._tbuf[0]))
        ns = self._ns(self._tbuf[rows - 1])
        self._add(self._state_ch, ns, msg.SerializeToString(), ns, first // self._block_cycles)
        self._rows = 0

    def _write_phase(self, t: float, ph: float) -> None:
        self._last_phase = ph
        code = int(ph) if np.isfinite(ph) and ph == int(ph) else -1
        name = Phase(code).name if code in Phase._value2member_map_ else ""
        msg = m.PhaseChange(phase=code, name=name)
        ns = self._ns(t)
        _stamp(msg.timestamp, ns)
        self._add(self._phase_ch, ns, msg.SerializeToString(), ns, 0)

    def _write_viz(self, t: float, row: np.ndarray) -> None:
        ns = self._ns(t)
        sec, nanos = divmod(ns, 1_000_000_000)
        add = self._add
        values = row.tolist()
        for cid, msg, fill in self._viz:
            fill(values, sec, nanos)
            add(cid, ns, msg.SerializeToString(), ns, 0)

    # -- lifecycle ------------------------------------------------------------------------------
    @property
    def n_samples(self) -> int:
        """Control cycles written so far."""
        return self._n

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, complete: bool = True, reason: str = "") -> Path:
        """Finish the file and move it to :attr:`path`; returns that path.

        ``complete=False`` marks an aborted session (``session_end.complete = "false"``). A second
        call does nothing.
        """
        if self._closed:
            return self.path
        if self._rows:
            self._write_block()
        self._mcap.flush()
        self._mcap.add_metadata(
            "session_end",
            {
                "complete": "true" if complete else "false",
                "reason": str(reason),
                "n_samples": str(self._n),
                "t_end": repr(float(self._last_t)) if self._n else "",
                "frames": json.dumps(self._frames, sort_keys=True),
                "events": str(self._n_events),
            },
        )
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self.partial_path, self.path)
        self._closed = True
        return self.path

    def __enter__(self) -> McapSessionWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close(complete=True)
        else:
            self.close(complete=False, reason=f"{exc_type.__name__}: {exc}")


def _stamp(ts: Any, ns: int) -> None:
    ts.seconds, ts.nanos = divmod(ns, 1_000_000_000)


# Fillers: closures over the message's sub-messages (fetched once) that copy one row's values in.
def _pose_filler(msg: Any, s: slice):
    stamp, pos, rot = msg.timestamp, msg.pose.position, msg.pose.orientation

    def fill(values: list, sec: int, nanos: int) -> None:
        stamp.seconds, stamp.nanos = sec, nanos
        pos.x, pos.y, pos.z, rot.x, rot.y, rot.z, rot.w = values[s]

    return fill


def _wrench_filler(msg: Any, s: slice):
    stamp, force, torque = msg.timestamp, msg.force, msg.torque

    def fill(values: list, sec: int, nanos: int) -> None:
        stamp.seconds, stamp.nanos = sec, nanos
        force.x, force.y, force.z, torque.x, torque.y, torque.z = values[s]

    return fill


def _joints_filler(msg: Any, slices: tuple[slice, slice, slice, slice]):
    sq, sdq, stau, scmd = slices
    stamp, position, velocity, effort, command = msg.timestamp, msg.position, msg.velocity, msg.effort, msg.effort_command

    def fill(values: list, sec: int, nanos: int) -> None:
        stamp.seconds, stamp.nanos = sec, nanos
        position[:] = values[sq]
        velocity[:] = values[sdq]
        effort[:] = values[stau]
        command[:] = values[scmd]

    return fill


def _transform_filler(tr: Any, s: slice):
    stamp, trans, rot = tr.timestamp, tr.translation, tr.rotation

    def fill(values: list, sec: int, nanos: int) -> None:
        stamp.seconds, stamp.nanos = sec, nanos
        trans.x, trans.y, trans.z, rot.x, rot.y, rot.z, rot.w = values[s]

    return fill


def mcap_sink_factory(path: str | os.PathLike, **options: Any):
    """A :class:`hardware.rig.SinkFactory` that opens a :class:`McapSessionWriter` at ``path``.

    ``options`` are passed to :meth:`McapSessionWriter.open`.
    """

    def open_sink(metadata: SessionMetadata, layout: ChannelLayout) -> McapSessionWriter:
        return McapSessionWriter.open(path, metadata, layout, **options)

    return open_sink
