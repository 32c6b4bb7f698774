"""What the asset modules share: inputs over many partitions, metadata helpers, session-named errors."""

import contextlib
import json
from collections.abc import Iterator

import dagster as dg
import numpy as np

from resources.storage import ProjectStorage

#: Every materialized partition of an upstream asset (the missing ones are left out, not an error).
ALL_SESSIONS = dg.AssetIn("recorded_session", metadata={"allow_missing_partitions": True})
ALL_LABELS = dg.AssetIn("compliance_labels", metadata={"allow_missing_partitions": True})
ALL_WRENCH = dg.AssetIn("estimated_wrench", metadata={"allow_missing_partitions": True})
#: The recording of the same session as the partition being materialized.
SAME_SESSION = dg.AssetIn("recorded_session", partition_mapping=dg.IdentityPartitionMapping())


def png_metadata(storage: ProjectStorage, asset: str, name: str, data: bytes) -> dg.MetadataValue:
    """Store PNG bytes as an artifact of ``asset`` and return a metadata link to it."""
    return dg.MetadataValue.path(str(storage.write_artifact(asset, name, data)))


def json_metadata(obj) -> dg.MetadataValue:
    """JSON metadata of nested lists, dicts and numpy arrays."""
    return dg.MetadataValue.json(json.loads(json.dumps(obj, default=lambda o: np.asarray(o).tolist())))


def md_table(header: list[str], rows: list[list]) -> str:
    """A Markdown table (header, then one line per row)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


@contextlib.contextmanager
def session_errors(session_id: str, what: str) -> Iterator[None]:
    """Turn the method layer's ValueError/KeyError on one session into a failure naming the session."""
    try:
        yield
    except dg.Failure:
        raise
    except (ValueError, KeyError) as err:
        reason = err.args[0] if isinstance(err, KeyError) and err.args else err
        raise dg.Failure(f"session {session_id}: {what}: {reason}") from err
