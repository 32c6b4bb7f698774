"""Recording assets: one MCAP per session partition, recorded through the rig resource."""


import hashlib
import json
import tempfile
import time
from pathlib import Path

from upath import UPath

import dagster as dg

from compliance.session import SessionRef, SessionSpec
from hardware.campaign import check_session_id
from resources.rig import RigResource
from resources.storage import ProjectStorage, atomic_write_bytes, publish_file

sessions_partitions = dg.DynamicPartitionsDefinition(name="sessions")
_RECORDING_CACHE: dict[tuple[str, int], object] = {}


def load_recording(ref: SessionRef):
    """The :class:`SessionRecording` behind a ref, validated; cached per process (path, size)."""
    from hardware.recording import read_session

    path = UPath(ref.path)
    key = (ref.path, ref.size_bytes)
    if key not in _RECORDING_CACHE:
        with ProjectStorage(base_dir=str(path.parent.parent)).local_file(path) as local:
            rec = read_session(local)
        if not rec.complete:
            raise dg.Failure(f"{ref.path}: recording is incomplete; re-record session {ref.session_id}")
        _RECORDING_CACHE.clear()  # keep one session's arrays resident, not the campaign's
        _RECORDING_CACHE[key] = rec
    return _RECORDING_CACHE[key]


def spec_fingerprint(spec: SessionSpec) -> str:
    """Short hash of a spec; part of the sensor's run key so an edited spec is re-recorded."""
    return hashlib.sha256(json.dumps(spec.to_dict(), sort_keys=True).encode()).hexdigest()[:12]


def write_spec(storage: ProjectStorage, spec: SessionSpec) -> None:
    atomic_write_bytes(storage.spec_path(spec.session_id),
                       json.dumps(spec.to_dict(), indent=2, sort_keys=True).encode())


def read_spec(storage: ProjectStorage, session_id: str) -> SessionSpec:
    path = storage.spec_path(check_session_id(session_id))
    if not path.exists():
        raise dg.Failure(
            f"session {session_id!r}: no spec at {path}. Register sessions with the "
            "`register_campaign` job (or `python -m pipelines.cli demo`) before recording them."
        )
    spec = SessionSpec.from_dict(json.loads(path.read_text()))
    if spec.session_id != session_id:
        raise dg.Failure(f"{path}: field session_id: expected {session_id!r}, found {spec.session_id!r}")
    return spec


@dg.asset(
    partitions_def=sessions_partitions,
    group_name="recording",
    kinds={"mujoco", "mcap"},
)
def recorded_session(
    context: dg.AssetExecutionContext, rig: RigResource, storage: ProjectStorage
) -> SessionRef:
    """One recorded session: 1 kHz bilateral state, ground truth where simulated, and camera frames, as MCAP."""
    from hardware.recording import mcap_sink_factory, read_session

    spec = read_spec(storage, context.partition_key)
    dest = storage.session_path(spec.session_id)
    device = rig.build_rig()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        local = Path(tmp) / dest.name
        with device:
            summary = device.record_session(spec, mcap_sink_factory(local))
        wall = time.perf_counter() - started
        recording = read_session(local)  # validates what was written before publishing it
        size = local.stat().st_size
        publish_file(local, dest)
    duration = float(recording.t[-1] - recording.t[0]) if recording.n_samples else 0.0
    if not recording.complete:
        raise dg.Failure(f"session {spec.session_id}: recording ended incomplete ({dest})")
    context.add_output_metadata({
        "path": dg.MetadataValue.path(str(dest)),
        "kind": spec.kind.value,
        "instruction": spec.instruction or "",
        "samples": recording.n_samples,
        "duration_s": round(duration, 3),
        "size_mb": round(size / 1e6, 3),
        "real_time_factor": round(duration / wall, 2) if wall > 0 else 0.0,
        "camera_frames": {k: len(v.jpeg) for k, v in recording.cameras.items()},
        "summary": dg.MetadataValue.json(json.loads(json.dumps(summary, default=str))),
    })
    return SessionRef(spec.session_id, str(dest), spec, recording.n_samples, duration, size, True)
