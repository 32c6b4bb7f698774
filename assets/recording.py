"""Recording assets: one MCAP per session partition, recorded through the rig resource."""


import json
import os
import tempfile
import time
from collections import OrderedDict
from pathlib import Path

from upath import UPath

import dagster as dg

from compliance.session import SessionRef
from resources.rig import RigResource
from resources.storage import ProjectStorage, publish_file

sessions_partitions = dg.DynamicPartitionsDefinition(name="sessions")
#: Decoded recordings kept per process, least recently used first out past this many bytes.
RECORDING_CACHE_BYTES = int(os.environ.get("FREE_COMPLIANCE_RECORDING_CACHE_MB", "2048")) * 2**20


class RecordingCache:
    """Each recording decoded once per process: keyed by (path, modification time, size), so a
    re-recorded session is decoded again; bounded by the bytes of the decoded arrays and frames."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple, tuple[object, int]] = OrderedDict()
        self.decodes = 0

    @staticmethod
    def _key(path: UPath) -> tuple:
        info = path.fs.info(path.path)
        stamp = next((info[k] for k in ("mtime", "LastModified", "last_modified", "created") if k in info), None)
        if stamp is None:
            raise dg.Failure(f"{path}: storage reports no modification time (found {sorted(info)})")
        return (str(path), str(stamp), int(info.get("size", -1)))

    @staticmethod
    def _nbytes(rec) -> int:
        return (sum(a.nbytes for a in rec.channels.values()) + rec.t.nbytes
                + sum(len(j) for cam in rec.cameras.values() for j in cam.jpeg))

    def get(self, ref: SessionRef):
        from hardware.recording import read_session

        path = UPath(ref.path)
        key = self._key(path)
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key][0]
        with ProjectStorage(base_dir=str(path.parent.parent)).local_file(path) as local:
            rec = read_session(local)
        self.decodes += 1
        if not rec.complete:
            raise dg.Failure(f"{ref.path}: recording is incomplete; re-record session {ref.session_id}")
        self._items[key] = (rec, self._nbytes(rec))
        while len(self._items) > 1 and sum(n for _, n in self._items.values()) > self.max_bytes:
            self._items.popitem(last=False)
        return rec

    def clear(self) -> None:
        self._items.clear()


RECORDINGS = RecordingCache(RECORDING_CACHE_BYTES)


def load_recording(ref: SessionRef):
    """The :class:`SessionRecording` behind a ref, validated; decoded once per process (see :class:`RecordingCache`).

    Where only the spec is needed, use ``ref.spec``: it needs no decoding.
    """
    return RECORDINGS.get(ref)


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

    spec = storage.read_spec(context.partition_key)
    dest = storage.session_path(spec.session_id)
    device = rig.build_rig(spec)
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
