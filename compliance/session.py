"""What a recording session is: its kind, its instruction, its metadata and its recorded arrays.

A session is one MCAP file. Its 1 kHz state is a set of named *channels*, each a fixed-width float
vector per control cycle (see :data:`STATE_CHANNELS`); simulators add ground-truth channels under
the ``truth.`` prefix that a real rig cannot provide. Downstream code reads a session as a
:class:`SessionRecording` of aligned numpy arrays, never the file.

Conventions: time in seconds since session start; joint quantities (7,) in rad, rad/s, N m;
poses ``[x, y, z, qx, qy, qz, qw]`` (7,) of the TCP in the arm's base frame (m, unit quaternion);
wrenches ``[fx, fy, fz, tx, ty, tz]`` (6,) in the follower base frame (N, N m), force exerted BY the
tool ON the environment.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MANNERS = ("normally", "firmly")
REFERENTS = ("left", "right")


class SessionKind(str, enum.Enum):
    STATIC_CALIBRATION = "static_calibration"
    FREE_SPACE_SWEEP = "free_space_sweep"
    DEMONSTRATION = "demonstration"


class Phase(enum.IntEnum):
    """Demonstration phase, recorded per control cycle in the ``phase`` channel."""

    HOLD = 0  # initial still hold used for the per-session wrench bias
    APPROACH = 1
    PRE_CONTACT = 2
    CONTACT = 3
    WIPING = 4
    RETRACT = 5
    MOVING = 6  # calibration / sweep motion
    STILL = 7  # calibration pose held still


def instruction_for(referent: str, manner: str) -> str:
    """The task string, e.g. ``"wipe the left mark firmly"``."""
    if referent not in REFERENTS:
        raise ValueError(f"referent: expected one of {REFERENTS}, found {referent!r}")
    if manner not in MANNERS:
        raise ValueError(f"manner: expected one of {MANNERS}, found {manner!r}")
    return f"wipe the {referent} mark {manner}"


#: Channels every rig records at the control rate: name -> width.
STATE_CHANNELS: dict[str, int] = {
    "leader.q": 7,
    "leader.dq": 7,
    "leader.tau_J": 7,
    "leader.tau_cmd": 7,
    "leader.pose": 7,
    "follower.q": 7,
    "follower.dq": 7,
    "follower.tau_J": 7,
    "follower.tau_cmd": 7,
    "follower.pose": 7,
    "phase": 1,
    "calibration_pose": 1,  # index of the static pose being held, -1 otherwise
}

#: Ground-truth channels a simulator adds (absent on real hardware).
TRUTH_CHANNELS: dict[str, int] = {
    "truth.contact_wrench": 6,  # true wrench of the eraser on the board, base frame, about the TCP
    "truth.intent_pose": 7,  # operator's intended hand pose
    "truth.hand_stiffness": 6,  # operator hand stiffness [N/m x3, N m/rad x3], board axes [u, v, n, ru, rv, rn]
    "truth.hand_damping": 6,
    "truth.intended_force": 1,  # normal force the operator aims for (N)
    "truth.ink_remaining": 2,  # fraction of ink left on [left, right] marks
}


@dataclass(frozen=True)
class ChannelLayout:
    """Ordered channel names and widths: how a flat per-cycle sample vector is split."""

    channels: tuple[tuple[str, int], ...]

    @classmethod
    def of(cls, widths: dict[str, int]) -> ChannelLayout:
        return cls(tuple(widths.items()))

    @property
    def width(self) -> int:
        return sum(w for _, w in self.channels)

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, w in self.channels:
            out[name] = slice(start, start + w)
            start += w
        return out

    def to_json(self) -> str:
        return json.dumps([[n, w] for n, w in self.channels])

    @classmethod
    def from_json(cls, text: str) -> ChannelLayout:
        return cls(tuple((str(n), int(w)) for n, w in json.loads(text)))


@dataclass(frozen=True)
class SessionSpec:
    """What to record. ``session_id`` is also the Dagster partition key."""

    session_id: str
    kind: SessionKind
    seed: int
    duration_s: float | None = None  # None: the kind's default
    operator: str | None = None  # demonstration only
    referent: str | None = None
    manner: str | None = None
    held_out: bool = False  # free-space sweeps kept out of the RFF fit
    speed: str | None = None  # free-space sweep: "slow" | "fast"
    cameras: bool = True
    camera_hz: float = 30.0
    camera_width: int = 224  # px, every camera of the session
    camera_height: int = 224
    #: Demonstration only: the rate (per second of wiping) of follower hold-backs, moments when the
    #: follower is slowed while the operator wipes on (see :mod:`hardware.mujoco_fr3.sessions`).
    #: 0: none, the paper's data.
    holdbacks_per_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", SessionKind(self.kind))
        if not (isinstance(self.holdbacks_per_s, (int, float)) and 0.0 <= self.holdbacks_per_s <= 5.0):
            raise ValueError(f"session {self.session_id}: holdbacks_per_s: expected a rate in [0, 5] per s, "
                             f"found {self.holdbacks_per_s!r}")
        if self.kind is SessionKind.DEMONSTRATION:
            instruction_for(self.referent or "", self.manner or "")
            if not self.operator:
                raise ValueError(f"session {self.session_id}: demonstration needs an operator")

    @property
    def instruction(self) -> str | None:
        if self.kind is SessionKind.DEMONSTRATION:
            return instruction_for(self.referent, self.manner)  # type: ignore[arg-type]
        return None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["kind"] = self.kind.value
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SessionSpec:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def fingerprint(self) -> str:
        """Short hash of every field: an edited spec has another fingerprint (and is re-recorded).
        Fields added later count only away from their default, so older specs keep theirs."""
        import hashlib

        d = self.to_dict()
        for name, default in _LATER_FIELDS.items():
            if d.get(name) == default:
                d.pop(name, None)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


#: Spec fields added after recordings existed, with the default that leaves a fingerprint unchanged.
_LATER_FIELDS = {"holdbacks_per_s": 0.0}


def _fields_from(cls, d: Any, where: str) -> dict[str, Any]:
    """Constructor arguments of dataclass ``cls`` from mapping ``d``; a missing required field is named."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, found {type(d).__name__}")
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            out[f.name] = d[f.name]
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ValueError(f"{where}: missing field {f.name!r} ({cls.__name__}); found fields {sorted(d)}")
    return out


def _floats(v: Any, n: int | None, where: str) -> tuple[float, ...]:
    out = tuple(float(x) for x in np.asarray(v, dtype=float).ravel())
    if n is not None and len(out) != n:
        raise ValueError(f"{where}: expected {n} numbers, found {len(out)}")
    return out


@dataclass(frozen=True)
class CouplingGains:
    """Joint-space bilateral coupling (authors' release): follower tau = K_q (q_l - q_f) - D_q dq_f
    + G_ff tau_ext,leader; leader tau = -G_fr tau_ext,follower; leader goal slew-limited."""

    K_q: tuple[float, ...]  # (7,) N m/rad
    D_q: tuple[float, ...]  # (7,) N m s/rad
    G_ff: float
    G_fr: float
    leader_slew_rad_s: float | None = None  # None: no slew limit

    def __post_init__(self) -> None:
        object.__setattr__(self, "K_q", _floats(self.K_q, 7, "coupling.K_q"))
        object.__setattr__(self, "D_q", _floats(self.D_q, 7, "coupling.D_q"))
        object.__setattr__(self, "G_ff", float(self.G_ff))
        object.__setattr__(self, "G_fr", float(self.G_fr))


@dataclass(frozen=True)
class CameraSettings:
    """One recorded camera stream: name and frame size in pixels."""

    name: str
    width: int
    height: int


@dataclass(frozen=True)
class PayloadTruth:
    """The tool a simulator mounts on the follower flange: mass (kg), CoM in the flange frame (m)."""

    mass_kg: float
    com_flange_m: tuple[float, ...]  # (3,)
    inertia_diag_kgm2: tuple[float, ...] = (0.0, 0.0, 0.0)  # (3,) about the CoM

    def __post_init__(self) -> None:
        object.__setattr__(self, "mass_kg", float(self.mass_kg))
        object.__setattr__(self, "com_flange_m", _floats(self.com_flange_m, 3, "payload.com_flange_m"))
        object.__setattr__(self, "inertia_diag_kgm2", _floats(self.inertia_diag_kgm2, 3, "payload.inertia_diag_kgm2"))


@dataclass(frozen=True)
class SimulatorTruth:
    """What only a simulator knows about its scene (absent on real hardware)."""

    payload: PayloadTruth
    base_R_board: tuple[tuple[float, ...], ...]  # (3, 3) board axes (columns u, v, n) in the follower base
    board_center_m: tuple[float, ...]  # (3,) follower base frame
    mismatch_seed: int | None  # seed of the simulator's deviation from the nominal model; None: no mismatch

    def __post_init__(self) -> None:
        if isinstance(self.payload, dict):
            object.__setattr__(self, "payload", PayloadTruth(**_fields_from(PayloadTruth, self.payload, "payload")))
        R = np.asarray(self.base_R_board, dtype=float)
        if R.shape != (3, 3):
            raise ValueError(f"simulator_truth.base_R_board: expected shape (3, 3), found {R.shape}")
        object.__setattr__(self, "base_R_board", tuple(tuple(float(x) for x in row) for row in R))
        object.__setattr__(self, "board_center_m", _floats(self.board_center_m, 3, "simulator_truth.board_center_m"))
        if self.mismatch_seed is not None:
            object.__setattr__(self, "mismatch_seed", int(self.mismatch_seed))

    @property
    def board_rotation(self) -> np.ndarray:
        """``base_R_board`` as a (3, 3) array."""
        return np.asarray(self.base_R_board, dtype=float)


#: Rig kinds that write a :class:`RigSettings` record.
RIG_KINDS = ("mujoco_fr3", "fake", "franka_fr3")


@dataclass(frozen=True)
class RigSettings:
    """The rig's settings, written by every rig the same way into each session's metadata.

    Fixed fields are what downstream code may read; ``description`` is a free-form account of the
    rig's models and configuration for people reading the file (no code reads it);
    ``simulator_truth`` is filled only by a simulator.
    """

    kind: str  # one of RIG_KINDS
    control_hz: float  # Hz
    tcp_offset_m: float  # flange to tool centre point along the flange z axis (m)
    coupling: CouplingGains
    cameras: tuple[CameraSettings, ...] = ()
    software: dict[str, str | None] = field(default_factory=dict)  # package -> version (None: not installed)
    description: dict[str, Any] = field(default_factory=dict)
    simulator_truth: SimulatorTruth | None = None

    def __post_init__(self) -> None:
        if self.kind not in RIG_KINDS:
            raise ValueError(f"rig settings: kind: expected one of {RIG_KINDS}, found {self.kind!r}")
        object.__setattr__(self, "control_hz", float(self.control_hz))
        object.__setattr__(self, "tcp_offset_m", float(self.tcp_offset_m))
        if isinstance(self.coupling, dict):
            object.__setattr__(self, "coupling", CouplingGains(**_fields_from(CouplingGains, self.coupling, "coupling")))
        cams = tuple(CameraSettings(**_fields_from(CameraSettings, c, "cameras[]")) if isinstance(c, dict) else c
                     for c in self.cameras)
        object.__setattr__(self, "cameras", cams)
        # Stored as JSON: normalise now so a record equals itself read back.
        object.__setattr__(self, "software", json.loads(json.dumps(dict(self.software))))
        object.__setattr__(self, "description", json.loads(json.dumps(dict(self.description))))
        if isinstance(self.simulator_truth, dict):
            object.__setattr__(self, "simulator_truth", SimulatorTruth(
                **_fields_from(SimulatorTruth, self.simulator_truth, "simulator_truth")))

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RigSettings:
        """Parse a stored record; raises ValueError naming the first missing field."""
        return cls(**_fields_from(cls, d, "rig settings"))


@dataclass(frozen=True)
class SessionMetadata:
    """Stored in the MCAP ``session`` metadata record."""

    spec: SessionSpec
    rig: RigSettings
    software_version: str
    control_hz: float = 1000.0
    created_at: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.rig, RigSettings):
            raise TypeError(f"session {self.spec.session_id}: rig: expected RigSettings, found {type(self.rig).__name__}")

    def to_record(self) -> dict[str, str]:
        """Flat string map for ``mcap`` metadata."""
        return {
            "spec": json.dumps(self.spec.to_dict()),
            "rig": json.dumps(self.rig.to_dict()),
            "software_version": self.software_version,
            "control_hz": repr(self.control_hz),
            "created_at": self.created_at,
            "extra": json.dumps(self.extra),
        }

    @classmethod
    def from_record(cls, rec: dict[str, str]) -> SessionMetadata:
        spec = SessionSpec.from_dict(json.loads(rec["spec"]))
        try:
            rig = RigSettings.from_dict(json.loads(rec["rig"]))
        except (ValueError, TypeError) as exc:
            raise ValueError(f"session {spec.session_id}: {exc} (recorded before the typed rig settings "
                             "record? re-record the session)") from None
        return cls(
            spec=spec,
            rig=rig,
            software_version=rec["software_version"],
            control_hz=float(rec["control_hz"]),
            created_at=rec.get("created_at", ""),
            extra=json.loads(rec.get("extra", "{}")),
        )


@dataclass
class CameraStream:
    """Frames of one camera: timestamps (F,) s and JPEG bytes, decoded on demand."""

    t: np.ndarray
    jpeg: list[bytes]

    def decode(self, i: int) -> np.ndarray:
        """RGB uint8 (H, W, 3) of frame ``i``."""
        import io

        from PIL import Image

        return np.asarray(Image.open(io.BytesIO(self.jpeg[i])).convert("RGB"))


@dataclass
class SessionRecording:
    """A session read back: aligned 1 kHz arrays plus camera streams.

    ``channels[name]`` is (N, width) float64 for every recorded channel; ``t`` is (N,).
    ``complete`` is False when the file ended without its closing record (a crash prefix).
    """

    metadata: SessionMetadata
    t: np.ndarray
    channels: dict[str, np.ndarray]
    cameras: dict[str, CameraStream]
    complete: bool
    events: list[tuple[float, str, dict[str, Any]]] = field(default_factory=list)

    @property
    def spec(self) -> SessionSpec:
        return self.metadata.spec

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.channels[name]
        except KeyError:
            raise KeyError(
                f"session {self.spec.session_id}: no channel {name!r}; recorded: {sorted(self.channels)}"
            ) from None

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class SessionRef:
    """A recorded session in storage: what downstream assets receive instead of the arrays."""

    session_id: str
    path: str  # UPath string of the MCAP file
    spec: SessionSpec
    n_samples: int
    duration_s: float
    size_bytes: int
    complete: bool

    @property
    def kind(self) -> SessionKind:
        return self.spec.kind
