"""A collection campaign: which sessions to record, with self-describing session ids.

Session ids are the Dagster partition keys, so they are readable and stable:
``calib-s000``, ``sweep-fast-s001``, ``sweep-slow-s002-heldout``, ``demo-op1-left-firmly-e00``.
Every session's seed is derived from the campaign seed and the session id, so re-recording one
session reproduces it exactly, independent of which other sessions exist.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field

from compliance.session import MANNERS, REFERENTS, SessionKind, SessionSpec

_SESSION_ID = re.compile(r"^[a-z0-9][a-z0-9-]{0,62}$")


def derive_seed(base_seed: int, session_id: str) -> int:
    """A 31-bit seed that depends only on the campaign seed and the session id."""
    digest = hashlib.sha256(f"{base_seed}:{session_id}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def check_session_id(session_id: str) -> str:
    if not _SESSION_ID.match(session_id):
        raise ValueError(
            f"session id {session_id!r}: expected lowercase letters, digits and '-', 1-63 characters"
        )
    return session_id


@dataclass(frozen=True)
class CampaignPlan:
    """Counts and durations of one collection campaign."""

    base_seed: int = 0
    calibration_sessions: int = 1
    sweeps_per_speed: int = 2  # per speed ("slow", "fast")
    held_out_sweeps_per_speed: int = 1  # of those, kept out of the RFF fit
    sweep_duration_s: float = 20.0
    operators: tuple[str, ...] = ("op0", "op1")
    episodes_per_cell: int = 1  # per (operator, referent, manner)
    demonstration_duration_s: float = 45.0  # time limit: the simulated operator stops once the mark is clean
    cameras: bool = True  # cameras are recorded on demonstrations only
    camera_hz: float = 30.0
    camera_px: int = 224  # square frames of every camera, fixed in each session's spec
    #: Follower hold-backs per second of wiping in every demonstration (0: none, the paper's collection).
    holdbacks_per_s: float = 0.0
    extra_tags: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.held_out_sweeps_per_speed > self.sweeps_per_speed:
            raise ValueError(
                "held_out_sweeps_per_speed: expected <= sweeps_per_speed "
                f"({self.sweeps_per_speed}), found {self.held_out_sweeps_per_speed}"
            )
        if self.camera_px < 8:
            raise ValueError(f"camera_px: expected >= 8, found {self.camera_px}")
        if not 0.0 <= self.holdbacks_per_s <= 5.0:
            raise ValueError(f"holdbacks_per_s: expected a rate in [0, 5] per s, found {self.holdbacks_per_s}")
        for name in ("calibration_sessions", "sweeps_per_speed", "episodes_per_cell"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, found {getattr(self, name)}")
        for op in self.operators:
            check_session_id(op)

    def sessions(self) -> list[SessionSpec]:
        """All sessions, calibration first, then sweeps, then demonstrations."""
        specs: list[SessionSpec] = []
        for i in range(self.calibration_sessions):
            sid = f"calib-s{i:03d}"
            specs.append(SessionSpec(sid, SessionKind.STATIC_CALIBRATION, derive_seed(self.base_seed, sid),
                                     cameras=False))
        n = 0
        for speed in ("slow", "fast"):
            for j in range(self.sweeps_per_speed):
                held_out = j >= self.sweeps_per_speed - self.held_out_sweeps_per_speed
                sid = f"sweep-{speed}-s{n:03d}" + ("-heldout" if held_out else "")
                specs.append(SessionSpec(sid, SessionKind.FREE_SPACE_SWEEP, derive_seed(self.base_seed, sid),
                                         duration_s=self.sweep_duration_s, held_out=held_out, speed=speed,
                                         cameras=False))
                n += 1
        for op in self.operators:
            for referent in REFERENTS:
                for manner in MANNERS:
                    for e in range(self.episodes_per_cell):
                        sid = f"demo-{op}-{referent}-{manner}-e{e:02d}"
                        specs.append(SessionSpec(
                            sid, SessionKind.DEMONSTRATION, derive_seed(self.base_seed, sid),
                            duration_s=self.demonstration_duration_s, operator=op, referent=referent,
                            manner=manner, cameras=self.cameras, camera_hz=self.camera_hz,
                            camera_width=self.camera_px, camera_height=self.camera_px,
                            holdbacks_per_s=self.holdbacks_per_s))
        for s in specs:
            check_session_id(s.session_id)
        return specs


#: Small enough for ``make demo`` on two CPU cores (small frames: rendering dominates recording time).
DEMO_PLAN = CampaignPlan(sweep_duration_s=12.0, demonstration_duration_s=40.0, camera_px=96)
#: Closer to the paper's collection (4 operators, 3 episodes per cell, 4 sweeps per speed).
FULL_PLAN = CampaignPlan(sweeps_per_speed=4, held_out_sweeps_per_speed=1, sweep_duration_s=30.0,
                         operators=("op0", "op1", "op2", "op3"), episodes_per_cell=3,
                         demonstration_duration_s=45.0)
#: The reproduction plan on 2 CPU cores: 4 operators x 2x2 cells x 3 episodes = 48 demonstrations, 64 px
#: cameras (the tiny backbone's input size), a time limit above the slowest clean wipe (37.7 s of 48).
REPRO_PLAN = CampaignPlan(sweeps_per_speed=3, held_out_sweeps_per_speed=1, sweep_duration_s=20.0,
                          operators=("op0", "op1", "op2", "op3"), episodes_per_cell=3,
                          demonstration_duration_s=45.0, camera_px=64)
PLANS = {"demo": DEMO_PLAN, "repro": REPRO_PLAN, "full": FULL_PLAN}
