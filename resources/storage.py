"""Project storage: one UPath base directory (local by default, any fsspec URL such as ``s3://bucket/fc``).

Everything the graph produces lives under it:
``sessions/<session_id>.mcap`` (recordings), ``session_specs/<session_id>.json`` (what to record),
``assets/<asset key>/<partition>.pkl`` (IO-manager values), ``artifacts/<asset>/...`` (PNGs, parquet,
markdown). Writes are atomic: a temporary sibling is written and renamed into place (object stores
publish an object only when its upload completes), so a half-written file never reads as valid.
"""


import contextlib
import json
import os
import pickle
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dagster import (
    ConfigurableIOManagerFactory,
    ConfigurableResource,
    Failure,
    InputContext,
    OutputContext,
    UPathIOManager,
)
from upath import UPath

from compliance.session import SessionSpec
from hardware.campaign import check_session_id

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def default_data_dir() -> str:
    """``$FREE_COMPLIANCE_DATA`` if set, else ``<project>/data``."""
    return os.environ.get("FREE_COMPLIANCE_DATA", str(PROJECT_ROOT / "data"))


def _is_local(path: UPath) -> bool:
    return getattr(path, "protocol", "") in ("", "file", "local")


def atomic_write_bytes(path: UPath, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see either nothing or the whole file."""
    path = UPath(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if _is_local(path):
        local = Path(path.path)
        tmp = local.with_name(f".{local.name}.{uuid.uuid4().hex}.tmp")
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, local)
        finally:
            tmp.unlink(missing_ok=True)
    else:
        path.write_bytes(data)


def publish_file(local_file: Path, dest: UPath) -> None:
    """Move a finished local file to ``dest`` atomically (rename locally, upload remotely)."""
    dest = UPath(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if _is_local(dest):
        target = Path(dest.path)
        tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
        if local_file.resolve() == target.resolve():
            return
        shutil.copyfile(local_file, tmp)
        os.replace(tmp, target)
    else:
        dest.fs.put_file(str(local_file), dest.path)


class AtomicPickleIOManager(UPathIOManager):
    """Pickles asset values under the storage base path, atomically."""

    extension = ".pkl"

    def dump_to_path(self, context: OutputContext, obj: Any, path: UPath) -> None:
        atomic_write_bytes(path, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))

    def load_from_path(self, context: InputContext, path: UPath) -> Any:
        with path.open("rb") as fh:
            return pickle.load(fh)


class StorageIOManager(ConfigurableIOManagerFactory):
    """IO manager factory: values under ``<base_dir>/assets``."""

    base_dir: str = default_data_dir()

    def create_io_manager(self, context) -> AtomicPickleIOManager:
        return AtomicPickleIOManager(base_path=UPath(self.base_dir) / "assets")


class ProjectStorage(ConfigurableResource):
    """Where recordings and artifacts go; the same base directory as the IO manager."""

    base_dir: str = default_data_dir()

    @property
    def root(self) -> UPath:
        return UPath(self.base_dir)

    def session_path(self, session_id: str) -> UPath:
        return self.root / "sessions" / f"{session_id}.mcap"

    def spec_path(self, session_id: str) -> UPath:
        return self.root / "session_specs" / f"{session_id}.json"

    def write_spec(self, spec: SessionSpec) -> UPath:
        """Register what session ``spec.session_id`` records (atomic JSON)."""
        path = self.spec_path(check_session_id(spec.session_id))
        atomic_write_bytes(path, json.dumps(spec.to_dict(), indent=2, sort_keys=True).encode())
        return path

    def read_spec(self, session_id: str) -> SessionSpec:
        """The registered spec of ``session_id``; a Dagster failure saying how to register it when missing."""
        path = self.spec_path(check_session_id(session_id))
        if not path.exists():
            raise Failure(
                f"session {session_id!r}: no spec at {path}. Register sessions with the "
                "`register_campaign` job (or `python -m pipelines.cli demo`) before recording them."
            )
        try:
            spec = SessionSpec.from_dict(json.loads(path.read_text()))
        except (ValueError, TypeError) as exc:
            raise Failure(f"{path}: not a session spec: {exc}") from None
        if spec.session_id != session_id:
            raise Failure(f"{path}: field session_id: expected {session_id!r}, found {spec.session_id!r}")
        return spec

    def artifact_path(self, asset: str, name: str) -> UPath:
        return self.root / "artifacts" / asset / name

    def write_artifact(self, asset: str, name: str, data: bytes) -> UPath:
        path = self.artifact_path(asset, name)
        atomic_write_bytes(path, data)
        return path

    @contextlib.contextmanager
    def local_file(self, path: UPath) -> Iterator[Path]:
        """A local path to read ``path`` from (itself when local, a downloaded copy otherwise)."""
        path = UPath(path)
        if _is_local(path):
            yield Path(path.path)
            return
        with tempfile.TemporaryDirectory() as tmp:
            local = Path(tmp) / path.name
            path.fs.get_file(path.path, str(local))
            yield local
