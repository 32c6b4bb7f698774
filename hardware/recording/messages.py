"""Protobuf message types of a session MCAP: the project's own ``compliance.*`` schemas and the
Foxglove ones it reuses.

The ``compliance.*`` types are built at import time from descriptors declared here (no protoc
step); ``schemas/compliance.proto`` is the same definition as a ``.proto`` file for readers of the
format, and a test keeps both in step. Every channel's MCAP schema is the serialized
``FileDescriptorSet`` of its type and dependencies, as Foxglove and ``mcap_protobuf`` expect.
"""

from __future__ import annotations

from typing import Any

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Vector3_pb2 import DESCRIPTOR as _VECTOR3_FILE
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf import timestamp_pb2 as _timestamp_pb2
from google.protobuf.descriptor_pb2 import FieldDescriptorProto as _F

PROTO_FILE_NAME = "compliance/recording.proto"
PACKAGE = "compliance"

_T = _F.Type
_L = _F.Label

# (message name, [(field name, number, type, label, type_name)]); type_name only for messages.
_MESSAGES: list[tuple[str, list[tuple[str, int, int, int, str]]]] = [
    (
        "StateBlock",
        [
            ("timestamp", 1, _T.TYPE_MESSAGE, _L.LABEL_OPTIONAL, ".google.protobuf.Timestamp"),
            ("first_index", 2, _T.TYPE_UINT64, _L.LABEL_OPTIONAL, ""),
            ("width", 3, _T.TYPE_UINT32, _L.LABEL_OPTIONAL, ""),
            ("rows", 4, _T.TYPE_UINT32, _L.LABEL_OPTIONAL, ""),
            ("t", 5, _T.TYPE_DOUBLE, _L.LABEL_REPEATED, ""),
            ("samples", 6, _T.TYPE_BYTES, _L.LABEL_OPTIONAL, ""),
        ],
    ),
    (
        "JointState",
        [
            ("timestamp", 1, _T.TYPE_MESSAGE, _L.LABEL_OPTIONAL, ".google.protobuf.Timestamp"),
            ("name", 2, _T.TYPE_STRING, _L.LABEL_REPEATED, ""),
            ("position", 3, _T.TYPE_DOUBLE, _L.LABEL_REPEATED, ""),
            ("velocity", 4, _T.TYPE_DOUBLE, _L.LABEL_REPEATED, ""),
            ("effort", 5, _T.TYPE_DOUBLE, _L.LABEL_REPEATED, ""),
            ("effort_command", 6, _T.TYPE_DOUBLE, _L.LABEL_REPEATED, ""),
        ],
    ),
    (
        "Wrench",
        [
            ("timestamp", 1, _T.TYPE_MESSAGE, _L.LABEL_OPTIONAL, ".google.protobuf.Timestamp"),
            ("frame_id", 2, _T.TYPE_STRING, _L.LABEL_OPTIONAL, ""),
            ("force", 3, _T.TYPE_MESSAGE, _L.LABEL_OPTIONAL, ".foxglove.Vector3"),
            ("torque", 4, _T.TYPE_MESSAGE, _L.LABEL_OPTIONAL, ".foxglove.Vector3"),
        ],
    ),
    (
        "PhaseChange",
        [
            ("timestamp", 1, _T.TYPE_MESSAGE, _L.LABEL_OPTIONAL, ".google.protobuf.Timestamp"),
            ("phase", 2, _T.TYPE_INT32, _L.LABEL_OPTIONAL, ""),
            ("name", 3, _T.TYPE_STRING, _L.LABEL_OPTIONAL, ""),
        ],
    ),
    (
        "Event",
        [
            ("timestamp", 1, _T.TYPE_MESSAGE, _L.LABEL_OPTIONAL, ".google.protobuf.Timestamp"),
            ("name", 2, _T.TYPE_STRING, _L.LABEL_OPTIONAL, ""),
            ("payload_json", 3, _T.TYPE_STRING, _L.LABEL_OPTIONAL, ""),
        ],
    ),
]


def file_descriptor_proto() -> descriptor_pb2.FileDescriptorProto:
    """The ``compliance/recording.proto`` file descriptor (proto3)."""
    fdp = descriptor_pb2.FileDescriptorProto(
        name=PROTO_FILE_NAME,
        package=PACKAGE,
        syntax="proto3",
        dependency=[_timestamp_pb2.DESCRIPTOR.name, _VECTOR3_FILE.name],
    )
    for msg_name, fields in _MESSAGES:
        m = fdp.message_type.add(name=msg_name)
        for name, number, ftype, label, type_name in fields:
            f = m.field.add(name=name, number=number, type=ftype, label=label, json_name=_camel(name))
            if type_name:
                f.type_name = type_name
    return fdp


def _camel(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(p.capitalize() for p in rest)


def _build_classes() -> dict[str, Any]:
    pool = descriptor_pool.Default()
    try:
        pool.FindFileByName(PROTO_FILE_NAME)
    except KeyError:
        pool.AddSerializedFile(file_descriptor_proto().SerializeToString())
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
        for name, _ in _MESSAGES
    }


_CLASSES = _build_classes()
StateBlock = _CLASSES["StateBlock"]
JointState = _CLASSES["JointState"]
Wrench = _CLASSES["Wrench"]
PhaseChange = _CLASSES["PhaseChange"]
Event = _CLASSES["Event"]

__all__ = [
    "CompressedImage",
    "Event",
    "FrameTransforms",
    "JointState",
    "PhaseChange",
    "PoseInFrame",
    "StateBlock",
    "Wrench",
    "file_descriptor_proto",
    "file_descriptor_set",
]


def file_descriptor_set(message_class: Any) -> bytes:
    """Serialized ``FileDescriptorSet`` of ``message_class``'s file and its dependencies,
    dependencies first (the MCAP ``protobuf`` schema encoding)."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd) -> None:
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    seen.add(message_class.DESCRIPTOR.file.name)
    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()
