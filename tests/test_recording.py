"""MCAP session recording: round trip, crash prefixes, bad files, Foxglove compatibility, overhead."""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from compliance.session import STATE_CHANNELS, ChannelLayout, SessionKind, SessionMetadata, SessionSpec
from hardware.fake import FakeRig, FakeRigConfig, MemorySink
from hardware.recording import (
    McapSessionWriter,
    RecordingError,
    list_topics,
    mcap_sink_factory,
    read_session,
    validate_recording,
)
from hardware.recording import messages as m

LAYOUT = ChannelLayout.of(STATE_CHANNELS)
CREATED = "2025-03-01T12:00:00.000000+00:00"


def _metadata(session_id: str = "s0", **spec_kw) -> SessionMetadata:
    spec = SessionSpec(session_id, spec_kw.pop("kind", SessionKind.FREE_SPACE_SWEEP), seed=spec_kw.pop("seed", 0), **spec_kw)
    return SessionMetadata(spec, FakeRig().settings, "0.1.0", created_at=CREATED)


def _smooth(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    data = np.cumsum(rng.normal(size=(n, LAYOUT.width)) * 1e-3, axis=0)
    data[:, LAYOUT.slices()["phase"]] = np.repeat(np.arange(n) // 700, 1)[:, None] % 8
    return data


class _Tee:
    """Sink factory writing to an MCAP file and memory at once."""

    def __init__(self, path: Path, **options):
        self.memory = MemorySink()
        self.path = path
        self.options = options

    def __call__(self, metadata, layout):
        self.memory(metadata, layout)
        self.writer = McapSessionWriter.open(self.path, metadata, layout, **self.options)
        return self

    def write_state(self, t, sample):
        self.memory.write_state(t, sample)
        self.writer.write_state(t, sample)

    def write_frame(self, camera, t, rgb):
        self.memory.write_frame(camera, t, rgb)
        self.writer.write_frame(camera, t, rgb)

    def write_event(self, t, name, payload):
        self.memory.write_event(t, name, payload)
        self.writer.write_event(t, name, payload)

    def close(self, complete=True, reason=""):
        self.memory.close(complete, reason)
        self.writer.close(complete, reason)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A 4.5 s FakeRig demonstration with cameras, recorded to MCAP and to memory."""
    path = tmp_path_factory.mktemp("demo") / "demo.mcap"
    rig = FakeRig(FakeRigConfig(seed=4, created_at=CREATED))
    rig.connect()
    spec = SessionSpec("demo-1", SessionKind.DEMONSTRATION, seed=9, duration_s=4.5, operator="op1", referent="right", manner="normally")
    tee = _Tee(path)
    summary = rig.record_session(spec, tee)
    return path, tee.memory, summary


# -- schemas ---------------------------------------------------------------------------------------


def _parse_proto(text: str) -> dict[str, list[tuple[str, str, str, int]]]:
    """Minimal .proto reader: message -> [(label, type, name, number)]."""
    text = re.sub(r"//[^\n]*", "", text)
    out = {}
    for name, body in re.findall(r"message\s+(\w+)\s*\{([^}]*)\}", text):
        fields = []
        for label, ftype, fname, num in re.findall(r"(repeated\s+)?([\w.]+)\s+(\w+)\s*=\s*(\d+)\s*;", body):
            fields.append(("repeated" if label else "", ftype, fname, int(num)))
        out[name] = fields
    return out


def test_proto_file_matches_runtime_descriptors():
    text = (Path(m.__file__).parent / "schemas" / "compliance.proto").read_text()
    parsed = _parse_proto(text)
    scalar = {1: "double", 4: "uint64", 13: "uint32", 5: "int32", 9: "string", 12: "bytes"}
    fdp = m.file_descriptor_proto()
    assert re.search(r'^package\s+compliance;', text, re.M)
    assert sorted(parsed) == sorted(msg.name for msg in fdp.message_type)
    for msg in fdp.message_type:
        expected = [
            ("repeated" if f.label == 3 else "", f.type_name.lstrip(".") if f.type == 11 else scalar[f.type], f.name, f.number)
            for f in msg.field
        ]
        assert parsed[msg.name] == expected, msg.name


# -- round trip -------------------------------------------------------------------------------------


def test_round_trip_bit_exact(demo):
    path, memory, summary = demo
    rec = read_session(path)
    ref = memory.to_recording()
    assert rec.complete
    assert rec.metadata == ref.metadata
    assert rec.n_samples == summary["n_samples"] == 4500
    assert rec.t.tobytes() == ref.t.tobytes()
    assert sorted(rec.channels) == sorted(STATE_CHANNELS)
    for name, a in ref.channels.items():
        assert rec[name].dtype == np.float64
        assert rec[name].tobytes() == a.tobytes(), name
    assert rec.events == ref.events
    assert [e[1] for e in rec.events][:2] == ["phase", "phase"]
    for cam, frames in memory.frames.items():
        stream = rec.cameras[cam]
        assert len(stream.jpeg) == len(frames) == summary["frames"][cam]
        np.testing.assert_allclose(stream.t, [t for t, _ in frames], rtol=0, atol=1e-9)
        for i in (0, len(frames) - 1):
            img = stream.decode(i)
            assert img.shape == (224, 224, 3) and img.dtype == np.uint8
            # JPEG is lossy: close to the original, not equal.
            err = np.abs(img.astype(int) - frames[i][1].astype(int)).mean()
            assert err < 3.0
    validate_recording(rec, STATE_CHANNELS)


def test_no_final_file_until_close_and_atomic_rename(tmp_path):
    path = tmp_path / "s.mcap"
    data = _smooth(600)
    w = McapSessionWriter.open(path, _metadata(), LAYOUT, flush_interval_s=0.05)
    for i in range(600):
        w.write_state(i / 1000, data[i])
    assert not path.exists()
    assert w.partial_path.exists() and w.partial_path.name == "s.mcap.partial"
    assert w.close() == path
    assert path.exists() and not w.partial_path.exists()
    rec = read_session(path)
    assert rec.complete and rec.n_samples == 600  # the last partial block (600 = 30 x 20) included
    assert w.close() == path  # second close is a no-op


def test_partial_last_block_is_written_on_close(tmp_path):
    path = tmp_path / "s.mcap"
    data = _smooth(1013)
    with McapSessionWriter.open(path, _metadata(), LAYOUT, block_cycles=25) as w:
        for i in range(1013):
            w.write_state(i / 1000, data[i])
    rec = read_session(path)
    assert rec.n_samples == 1013
    assert rec["follower.q"].tobytes() == np.ascontiguousarray(data[:, LAYOUT.slices()["follower.q"]]).tobytes()


def test_crash_prefix_from_partial_copy(tmp_path):
    path = tmp_path / "s.mcap"
    data = _smooth(3000, seed=2)
    w = McapSessionWriter.open(path, _metadata(), LAYOUT, flush_interval_s=0.1)
    snapshot = tmp_path / "crashed.mcap.partial"
    for i in range(3000):
        w.write_state(i / 1000, data[i])
        if i == 2345:
            shutil.copyfile(w.partial_path, snapshot)  # what a killed process leaves behind
    w.close()
    rec = read_session(snapshot)
    assert not rec.complete
    n = rec.n_samples
    # Flushed every 100 ms of session time: at most ~120 ms lost, whole blocks only.
    assert 2200 <= n <= 2346 and n % 20 == 0
    np.testing.assert_array_equal(rec.t, np.arange(n) / 1000)
    for name, s in LAYOUT.slices().items():
        assert rec[name].tobytes() == np.ascontiguousarray(data[:n, s]).tobytes()
    topics = {ti.topic: ti for ti in list_topics(snapshot)}
    assert topics["/state/block"].message_count == n // 20


@pytest.mark.parametrize("fraction", [0.35, 0.7, 0.999])
def test_truncated_file_reads_as_prefix(demo, tmp_path, fraction):
    path, memory, _ = demo
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: int(len(raw) * fraction)])
    rec = read_session(cut)
    assert not rec.complete
    n = rec.n_samples
    assert 0 < n <= 4500
    ref = memory.to_recording()
    for name in STATE_CHANNELS:
        assert rec[name].tobytes() == ref[name][:n].tobytes()
    # Cameras hold a prefix too, each frame intact.
    for cam, stream in rec.cameras.items():
        assert stream.decode(len(stream.jpeg) - 1).shape == (224, 224, 3)


def test_truncated_inside_summary_is_incomplete(demo, tmp_path):
    path, _, _ = demo
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[:-30])  # footer gone, all data intact
    rec = read_session(cut)
    assert not rec.complete and rec.n_samples == 4500


def test_truncated_before_metadata_or_first_block_raises(tmp_path):
    path = tmp_path / "s.mcap"
    data = _smooth(400)
    with McapSessionWriter.open(path, _metadata(), LAYOUT) as w:
        for i in range(400):
            w.write_state(i / 1000, data[i])
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[:40])
    with pytest.raises(RecordingError, match=r"cut\.mcap: truncated MCAP: cut at byte \d+ of 40, before the 'session' metadata record"):
        read_session(cut)
    cut.write_bytes(raw[:5])
    with pytest.raises(RecordingError, match="truncated MCAP: 5 bytes, shorter than the magic"):
        read_session(cut)
    # Header and metadata survive, no chunk does: the writer flushes the metadata first.
    w = McapSessionWriter.open(tmp_path / "b.mcap", _metadata(), LAYOUT)
    head = w.partial_path.read_bytes()
    w.close()
    cut.write_bytes(head)
    with pytest.raises(RecordingError, match="before the first complete state block"):
        read_session(cut)


def test_aborted_session_is_kept_and_marked_incomplete(tmp_path):
    path = tmp_path / "s.mcap"
    data = _smooth(500)
    with pytest.raises(KeyboardInterrupt):
        with McapSessionWriter.open(path, _metadata(), LAYOUT) as w:
            for i in range(500):
                w.write_state(i / 1000, data[i])
            raise KeyboardInterrupt
    assert path.exists() and not w.partial_path.exists()
    rec = read_session(path)
    assert not rec.complete and rec.n_samples == 500
    with open(path, "rb") as f:
        end = {md.name: md.metadata for md in make_reader(f).iter_metadata()}["session_end"]
    assert end["complete"] == "false" and end["reason"] == "KeyboardInterrupt: " and end["n_samples"] == "500"


def test_fake_rig_aborted_session(tmp_path):
    class Boom(Exception):
        pass

    rig = FakeRig(FakeRigConfig(seed=0))
    rig.connect()
    path = tmp_path / "a.mcap"
    factory = mcap_sink_factory(path)

    def failing(metadata, layout):
        sink = factory(metadata, layout)
        real = sink.write_state
        calls = [0]

        def write_state(t, sample):
            calls[0] += 1
            if calls[0] > 700:
                raise Boom("protective stop")
            real(t, sample)

        sink.write_state = write_state
        return sink

    spec = SessionSpec("a", SessionKind.FREE_SPACE_SWEEP, seed=1, duration_s=2.0, cameras=False)
    with pytest.raises(Boom):
        rig.record_session(spec, failing)
    rec = read_session(path)
    assert not rec.complete and rec.n_samples == 700 and rec.cameras == {}


# -- bad files --------------------------------------------------------------------------------------


def test_empty_file(tmp_path):
    p = tmp_path / "e.mcap"
    p.write_bytes(b"")
    with pytest.raises(RecordingError, match=r"e\.mcap: empty file \(0 bytes\)"):
        read_session(p)


def test_not_an_mcap(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"PK\x03\x04 this is a zip, not an mcap" * 10)
    with pytest.raises(RecordingError, match=r"x\.mcap: not an MCAP file \(starts with b'PK"):
        read_session(p)
    assert issubclass(RecordingError, ValueError)


def _foreign(path: Path, metadata: dict[str, dict[str, str]], state_schema: str | None = None) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="other-tool")
        for name, rec in metadata.items():
            w.add_metadata(name, rec)
        sid = w.register_schema("Thing", "jsonschema", b"{}")
        cid = w.register_channel("/thing", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        if state_schema is not None:
            sid2 = w.register_schema(state_schema, "jsonschema", b"{}")
            cid2 = w.register_channel("/state/block", "json", sid2)
            w.add_message(cid2, 2, b"{}", 2)
        w.finish()


def test_foreign_mcap(tmp_path):
    p = tmp_path / "f.mcap"
    _foreign(p, {"robot": {"a": "b"}})
    with pytest.raises(RecordingError, match=r"f\.mcap: foreign MCAP: no 'session' metadata record \(metadata records: \['robot'\]\)"):
        read_session(p)
    session = _metadata().to_record()
    _foreign(p, {"session": session})
    with pytest.raises(RecordingError, match="foreign MCAP: no 'layout' metadata record"):
        read_session(p)
    layout = {"channels": LAYOUT.to_json(), "width": str(LAYOUT.width)}
    _foreign(p, {"session": session, "layout": layout})
    with pytest.raises(RecordingError, match="foreign MCAP: no /state/block channel"):
        read_session(p)
    _foreign(p, {"session": session, "layout": layout}, state_schema="Other")
    with pytest.raises(RecordingError, match=r"/state/block has schema 'Other' \(jsonschema\), expected 'compliance.StateBlock'"):
        read_session(p)
    assert [t.topic for t in list_topics(p)] == ["/state/block", "/thing"]


def _crafted(path: Path, blocks: list[tuple[list[float], np.ndarray, int]], layout: ChannelLayout = LAYOUT) -> None:
    """A session file with hand-made state blocks (t, samples, declared width)."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("session", _metadata().to_record())
        w.add_metadata("layout", {"channels": layout.to_json(), "width": str(layout.width)})
        sid = w.register_schema("compliance.StateBlock", "protobuf", m.file_descriptor_set(m.StateBlock))
        cid = w.register_channel("/state/block", "protobuf", sid)
        first = 0
        for t, samples, width in blocks:
            msg = m.StateBlock(first_index=first, width=width, rows=len(t), t=t, samples=samples.astype("<f8").tobytes())
            w.add_message(cid, int(t[-1] * 1e9), msg.SerializeToString(), int(t[-1] * 1e9))
            first += len(t)
        w.add_metadata("session_end", {"complete": "true"})
        w.finish()


def test_layout_mismatch(tmp_path):
    p = tmp_path / "l.mcap"
    W = LAYOUT.width
    _crafted(p, [([0.0, 0.001], np.zeros((2, W)), W), ([0.002, 0.003], np.zeros((2, W + 1)), W + 1)])
    with pytest.raises(RecordingError, match=rf"l\.mcap: layout mismatch: block of samples 2\.\.3 has width {W + 1}, layout width is {W}"):
        read_session(p)
    _crafted(p, [([0.0, 0.001, 0.002], np.zeros((2, W)), W)])
    with pytest.raises(RecordingError, match=rf"holds 3 times and {2 * W * 8} bytes, expected 3 times and {3 * W * 8} bytes"):
        read_session(p)


def test_non_monotonic_time(tmp_path):
    p = tmp_path / "t.mcap"
    W = LAYOUT.width
    _crafted(p, [([0.0, 0.001], np.zeros((2, W)), W), ([0.002, 0.002], np.zeros((2, W)), W)])
    with pytest.raises(RecordingError, match=r"non-monotonic time: t\[3\] = 0\.002 s is not after t\[2\] = 0\.002 s"):
        read_session(p)
    _crafted(p, [([0.0, 0.001], np.ones((2, W)), W), ([0.002, 0.003], np.ones((2, W)), W)])
    rec = read_session(p)
    assert rec.complete and rec.n_samples == 4 and np.all(rec["leader.q"] == 1.0)


def test_validate_recording_messages(demo):
    rec = read_session(demo[0])
    validate_recording(rec, ["leader.q", "phase"])
    with pytest.raises(RecordingError, match=r"session demo-1: missing channel 'truth.contact_wrench' \(expected shape \(4500, 6\)\)"):
        validate_recording(rec, {"truth.contact_wrench": 6})
    with pytest.raises(RecordingError, match=r"session demo-1: channel 'follower.q': expected shape \(4500, 6\), found \(4500, 7\)"):
        validate_recording(rec, {"follower.q": 6})
    rec.channels["phase"] = rec.channels["phase"][:-1]
    with pytest.raises(RecordingError, match=r"channel 'phase': expected shape \(4500, 1\), found \(4499, 1\)"):
        validate_recording(rec, STATE_CHANNELS)


def test_writer_input_validation(tmp_path):
    w = McapSessionWriter.open(tmp_path / "v.mcap", _metadata(), LAYOUT)
    with pytest.raises(ValueError, match=rf"sample: expected shape \({LAYOUT.width},\) \(layout width\), found \(3,\)"):
        w.write_state(0.0, np.zeros(3))
    w.write_state(0.0, np.zeros(LAYOUT.width))
    with pytest.raises(ValueError, match=r"t: expected > previous sample time 0\.0, found 0\.0"):
        w.write_state(0.0, np.zeros(LAYOUT.width))
    with pytest.raises(ValueError, match="camera: expected a name"):
        w.write_frame("scene/1", 0.0, np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"rgb: expected uint8 \(H, W, 3\), found float64 \(4, 4, 3\)"):
        w.write_frame("scene", 0.0, np.zeros((4, 4, 3)))
    w.close()
    with pytest.raises(RuntimeError, match="write_state after close"):
        w.write_state(1.0, np.zeros(LAYOUT.width))
    with pytest.raises(ValueError, match="compression: expected one of"):
        McapSessionWriter.open(tmp_path / "w.mcap", _metadata(), LAYOUT, compression="gzip")
    with pytest.raises(TypeError, match="McapSessionWriter.open"):
        McapSessionWriter()


# -- Foxglove compatibility -------------------------------------------------------------------------


def test_foxglove_readers_decode_the_file(demo):
    path, memory, _ = demo
    ref = memory.to_recording()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert topics["/follower/tcp_pose"] == "foxglove.PoseInFrame"
        assert topics["/leader/tcp_pose"] == "foxglove.PoseInFrame"
        assert topics["/camera/scene"] == "foxglove.CompressedImage"
        assert topics["/tf"] == "foxglove.FrameTransforms"
        assert topics["/follower/joint_states"] == "compliance.JointState"
        poses = list(reader.iter_decoded_messages(topics=["/follower/tcp_pose"]))
        assert len(poses) == 225  # 50 Hz over 4.5 s
        for k in (0, 123, 224):
            _, _, msg, dec = poses[k]
            assert type(dec).DESCRIPTOR.full_name == "foxglove.PoseInFrame"
            i = 20 * k
            p = ref["follower.pose"][i]
            assert dec.frame_id == "follower_base"
            assert msg.log_time - 1_740_830_400_000_000_000 == round(ref.t[i] * 1e9)
            got = [dec.pose.position.x, dec.pose.position.y, dec.pose.position.z,
                   dec.pose.orientation.x, dec.pose.orientation.y, dec.pose.orientation.z, dec.pose.orientation.w]
            assert got == p.tolist()
        _, _, _, js = next(iter(reader.iter_decoded_messages(topics=["/leader/joint_states"])))
        assert list(js.position) == ref["leader.q"][0].tolist() and list(js.name)[0] == "fr3_joint1"
        _, _, _, img = next(iter(reader.iter_decoded_messages(topics=["/camera/wrist"])))
        assert img.format == "jpeg" and img.data[:2] == b"\xff\xd8"
        phases = [d.name for _, _, _, d in reader.iter_decoded_messages(topics=["/phase"])]
        assert phases == ["HOLD", "APPROACH", "PRE_CONTACT", "CONTACT", "WIPING", "RETRACT"]
        md = {r.name: r.metadata for r in reader.iter_metadata()}
        assert SessionMetadata.from_record(md["session"]) == ref.metadata
        assert ChannelLayout.from_json(md["layout"]["channels"]) == LAYOUT
        assert md["session_end"]["complete"] == "true"


def test_list_topics(demo):
    topics = {t.topic: t for t in list_topics(demo[0])}
    assert topics["/state/block"].message_count == 4500 // 20
    assert topics["/state/block"].schema == "compliance.StateBlock"
    assert topics["/camera/scene"].message_count == demo[2]["frames"]["scene"] == 135
    assert topics["/follower/tcp_pose"].start_s == 0.0 and topics["/follower/tcp_pose"].end_s == pytest.approx(4.48)


# -- overhead and size --------------------------------------------------------------------------------


def _write_minute_fraction(path: Path, seconds: float, cameras: bool) -> tuple[float, int]:
    rig = FakeRig(FakeRigConfig(seed=0, created_at=CREATED))
    rig.connect()
    spec = SessionSpec("size", SessionKind.FREE_SPACE_SWEEP, seed=0, duration_s=seconds, cameras=cameras)
    rig.record_session(spec, mcap_sink_factory(path))
    return os.path.getsize(path) * 60.0 / seconds


def test_writer_overhead_and_size(tmp_path, capsys):
    n = 5000
    data = _smooth(n, seed=5)
    data[:, LAYOUT.slices()["phase"]] = 4.0
    w = McapSessionWriter.open(tmp_path / "o.mcap", _metadata(), LAYOUT)
    t0 = time.perf_counter()
    for i in range(n):
        w.write_state(i / 1000, data[i])
    per_call_us = (time.perf_counter() - t0) / n * 1e6
    w.close()
    with_cam = _write_minute_fraction(tmp_path / "c.mcap", 3.0, True)
    without = _write_minute_fraction(tmp_path / "n.mcap", 3.0, False)
    with capsys.disabled():
        print(
            f"\nMCAP writer: {per_call_us:.1f} us per write_state (1 kHz, width {LAYOUT.width}); "
            f"{with_cam / 1e6:.1f} MB/min with 2 cameras 30 Hz 224x224, {without / 1e6:.1f} MB/min without"
        )
    # Loose bound: the 2-core machine is shared; the measured figure is the report.
    assert per_call_us < 60.0
    assert with_cam > without


def test_corrupt_chunk_is_reported(demo, tmp_path):
    path, _, _ = demo
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[3]
    raw = bytearray(path.read_bytes())
    raw[chunk.chunk_start_offset + chunk.chunk_length - 100] ^= 0xFF  # inside the compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(RecordingError, match=rf"bad\.mcap: corrupt MCAP record \(opcode 0x6\) at byte {chunk.chunk_start_offset}"):
        read_session(bad)


def test_killed_process_leaves_a_readable_prefix(tmp_path):
    """A writer process that dies without closing (os._exit skips every flush and finaliser)."""
    import subprocess
    import sys

    path = tmp_path / "k.mcap"
    script = f"""
import os, numpy as np
from hardware.recording import McapSessionWriter
from compliance.session import STATE_CHANNELS, ChannelLayout, SessionKind, SessionMetadata, SessionSpec
layout = ChannelLayout.of(STATE_CHANNELS)
from hardware.fake import FakeRig
md = SessionMetadata(SessionSpec("k", SessionKind.FREE_SPACE_SWEEP, seed=0), FakeRig().settings, "0.1.0")
w = McapSessionWriter.open({str(path)!r}, md, layout, flush_interval_s=0.1)
for i in range(1555):
    w.write_state(i / 1000, np.full(layout.width, float(i)))
os._exit(0)
"""
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60)
    assert not path.exists()
    rec = read_session(path.with_name("k.mcap.partial"))
    assert not rec.complete
    assert 1400 <= rec.n_samples <= 1555
    np.testing.assert_array_equal(rec["follower.q"][:, 0], np.arange(rec.n_samples, dtype=float))


def test_fast_message_adder_writes_the_library_bytes():
    """The writer's own add_message (mcap 1.6 internals) against the library's method: the same file,
    byte for byte, over several chunks, two channels and out-of-order log times."""
    import io

    from mcap.writer import CompressionType, Writer

    from hardware.recording.writer import _message_adder

    rng = np.random.default_rng(7)
    payloads = [rng.bytes(int(n)) for n in rng.integers(1, 3000, 600)]
    times = 10_000_000 + np.cumsum(rng.integers(0, 2_000_000, 600))
    times[::50] -= 5_000_000  # a few out of order
    files = []
    for fast in (False, True):
        buf = io.BytesIO()
        w = Writer(buf, chunk_size=64 * 1024, compression=CompressionType.LZ4)
        w.start(profile="test", library="test")
        sid = w.register_schema("s", "jsonschema", b"{}")
        chans = [w.register_channel(f"/c{i}", "json", sid) for i in range(2)]
        add = _message_adder(w) if fast else w.add_message
        if fast:
            assert add is not w.add_message  # the fast path is the one under test (mcap 1.6)
        for i, (data, t) in enumerate(zip(payloads, times)):
            add(chans[i % 2], int(t), data, int(t), sequence=i)
        w.finish()
        files.append(buf.getvalue())
    assert files[0] == files[1]
