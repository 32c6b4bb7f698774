"""A simulated human operator holding the leader arm during a wiping demonstration.

The hand is an impedance (anisotropic, time-varying stiffness and damping) around an intended
hand trajectory; it applies its wrench at the leader TCP. The trajectory runs through the phases of
:class:`compliance.session.Phase`: a still hold, approach above the instructed mark, pre-contact
descent, contact (pressing up to the intended force), wiping strokes over the mark, retract and
a short still hold. A person wipes until the mark is clean: the operator looks at the instructed
mark while wiping and, once less than :data:`CLEAN_FRACTION` of its ink is left, finishes the pass
under way and retracts; the session's duration is only a time limit.

A human closes the loop on felt force: from contact on, the operator adjusts its intended depth
(along the board normal) until the normal force it feels through the leader matches the force it
aims for. The manner changes the behaviour in a physically meaningful way: wiping "firmly" means a
stiffer in-plane hand (resisting being deflected off the stroke) and a higher intended normal
force, which the depth loop turns into a deeper intended equilibrium.

Each operator identity (``op0`` .. ``op3``, or any name) has its own style drawn from a seed
derived from the name; each episode perturbs that style with the session seed.

Coordinates: hand stiffness, damping and the intent trajectory are planned in the board frame
``[u, v, n]`` (see :mod:`hardware.mujoco_fr3.scene`); ``w`` is the height along ``n`` above the
wiping surface. The leader's virtual workspace coincides with the follower's: a leader pose in the
leader base frame is compared with the board as if the board were at the same place.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.signal import butter, sosfilt

from compliance.session import MANNERS, REFERENTS, Phase

OPERATORS = ("op0", "op1", "op2", "op3")
#: Phase durations (s) around the wiping, which lasts until the mark is clean (or the time limit).
PHASE_DURATIONS = {
    Phase.HOLD: 1.0,
    Phase.APPROACH: 2.5,
    Phase.PRE_CONTACT: 2.0,
    Phase.CONTACT: 1.0,
    Phase.RETRACT: 2.5,
}
RETRACT_MOVE_S = 2.0  # of the retract phase: back to the start pose, then held still
MIN_WIPING_S = 3.0
#: The operator stops wiping, at the end of the pass under way, once the instructed mark holds
#: less than this fraction of its ink (the mean over the mark, as judged by looking at it).
CLEAN_FRACTION = 0.10
PRE_CONTACT_HOVER = 0.015  # m above the board where the slow final approach starts
PRE_CONTACT_FAST = 0.4  # fraction of the pre-contact phase spent getting there
#: Default time limit of a demonstration (s); it ends earlier once the mark is clean.
DEFAULT_DEMO_S = 45.0


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 10 s^3 - 15 s^4 + 6 s^5 of ``s`` clipped to [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def _name_seed(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


@dataclass(frozen=True)
class OperatorStyle:
    """How one person demonstrates. Stiffness N/m (translational), N m/rad (rotational)."""

    name: str
    k_free: float  # translational hand stiffness while moving in free space
    k_inplane: float  # in-plane stiffness while wiping "normally"
    firm_inplane_factor: float  # in-plane stiffness multiplier for "firmly"
    k_normal: float  # stiffness along the board normal while in contact
    firm_normal_factor: float
    k_rot: float
    firm_rot_factor: float
    v_over_u: float  # in-plane stiffness across the stroke relative to along it
    zeta: float  # damping ratio of the hand
    hand_mass: float  # kg, sets damping = 2 zeta sqrt(k m)
    hand_inertia: float  # kg m^2 for the rotational damping
    force_normally: float  # N, intended normal force
    force_firmly: float
    stroke_speed: float  # m/s, mean speed along the stroke
    firm_speed_factor: float
    stroke_overshoot: float  # m past each side of the mark
    depth_gain: float  # m/(N s): how fast the intended depth follows the force error
    correction_rate: float  # 1/s: how fast the operator corrects a seen pose error (integral action)
    perception_hz: float  # bandwidth of the felt force
    tremor_std: float  # m, physiological tremor (8-12 Hz)
    modulation: float  # relative amplitude of slow stiffness variation
    modulation_hz: float

    @classmethod
    def from_name(cls, name: str) -> OperatorStyle:
        """The style of operator ``name`` (deterministic in the name)."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"operator: expected a non-empty name, found {name!r}")
        rng = np.random.default_rng(_name_seed(name))
        ln = lambda mu, s: float(mu * np.exp(rng.normal(0.0, s)))  # noqa: E731
        return cls(
            name=name,
            k_free=ln(350.0, 0.15),
            k_inplane=ln(450.0, 0.15),
            firm_inplane_factor=ln(2.2, 0.08),
            k_normal=ln(450.0, 0.15),
            firm_normal_factor=ln(1.15, 0.05),
            k_rot=ln(25.0, 0.15),
            firm_rot_factor=ln(1.4, 0.08),
            v_over_u=ln(0.8, 0.1),
            zeta=float(np.clip(rng.normal(0.75, 0.06), 0.55, 0.95)),
            hand_mass=ln(1.5, 0.1),
            hand_inertia=ln(0.01, 0.1),
            force_normally=float(np.clip(rng.normal(6.0, 0.5), 4.5, 7.5)),
            force_firmly=float(np.clip(rng.normal(10.0, 0.6), 8.5, 12.0)),
            stroke_speed=ln(0.12, 0.12),
            firm_speed_factor=ln(0.95, 0.05),
            stroke_overshoot=float(rng.uniform(0.015, 0.03)),
            depth_gain=ln(0.012, 0.15),
            correction_rate=ln(1.5, 0.15),
            perception_hz=ln(6.0, 0.15),
            tremor_std=ln(3e-4, 0.2),
            modulation=float(rng.uniform(0.08, 0.18)),
            modulation_hz=float(rng.uniform(0.15, 0.4)),
        )

    def to_settings(self) -> dict:
        return asdict(self)


@dataclass
class HandPlan:
    """The operator's plan for one demonstration, one row per 1 kHz sample.

    ``intent_uvw`` (N, 3) board coordinates (m) of the intended TCP position before the depth
    loop; ``intent_vel`` (N, 3) its velocity (m/s, board axes); ``R_intent`` (3, 3) intended TCP
    orientation (base frame); ``K`` and ``D`` (N, 6) hand stiffness and damping on board axes
    ``[u, v, n, rot_u, rot_v, rot_n]``; ``force`` (N,) intended normal force (N);
    ``force_loop`` (N,) whether the depth loop is active; ``phase`` (N,) :class:`Phase` values.

    Wiping is ``n_passes`` passes of ``pass_s`` seconds each (one pass = one half stroke over the
    mark, ending at rest at a turning point) from ``wiping_start_s``; :meth:`end_wiping` cuts it
    short, after which the plan (and N) is shorter.
    """

    intent_uvw: np.ndarray
    intent_vel: np.ndarray
    R_intent: np.ndarray
    K: np.ndarray
    D: np.ndarray
    force: np.ndarray
    force_loop: np.ndarray
    phase: np.ndarray
    referent: str
    manner: str
    wiping_start_s: float = 0.0
    pass_s: float = 1.0
    n_passes: int = 1
    ended_by: str = "time_limit"  # or "clean": the operator saw the mark clean
    seen_clean_s: float | None = None
    _build: Callable[[int], dict] | None = field(default=None, repr=False)

    @property
    def n_steps(self) -> int:
        return int(self.phase.shape[0])

    @property
    def wiping_s(self) -> float:
        return self.n_passes * self.pass_s

    def end_wiping(self, t: float) -> bool:
        """Wipe no further than the end of the pass under way at time ``t`` (s): the rows from
        there on become the retract and the final still hold (the rows before are unchanged).
        Returns whether the plan changed (False when that pass is the last one anyway)."""
        if self._build is None:
            raise RuntimeError("end_wiping: this plan cannot be re-planned")
        passes = max(1, int(math.ceil((t - self.wiping_start_s) / self.pass_s - 1e-9)))
        if passes >= self.n_passes:
            return False
        for name, value in self._build(passes).items():
            setattr(self, name, value)
        self.n_passes = passes
        return True


def plan_demonstration(
    style: OperatorStyle,
    referent: str,
    manner: str,
    mark_center_uv: tuple[float, float],
    mark_size_uv: tuple[float, float],
    start_uvw: np.ndarray,
    R_intent: np.ndarray,
    duration_s: float,
    dt: float,
    rng: np.random.Generator,
) -> HandPlan:
    """Plan the hand trajectory and impedance of one demonstration (all arrays precomputed).

    ``duration_s`` is the time limit: the plan wipes as many whole passes as fit, and the
    operator may end the wiping earlier (:meth:`HandPlan.end_wiping`) once the mark is clean.
    """
    if referent not in REFERENTS:
        raise ValueError(f"referent: expected one of {REFERENTS}, found {referent!r}")
    if manner not in MANNERS:
        raise ValueError(f"manner: expected one of {MANNERS}, found {manner!r}")
    fixed = sum(PHASE_DURATIONS.values())
    if duration_s < fixed + MIN_WIPING_S:
        raise ValueError(f"duration_s: a demonstration needs >= {fixed + MIN_WIPING_S} s, found {duration_s}")
    firm = manner == "firmly"
    # Per-episode variation of the operator's style; every draw happens here, before any
    # re-planning, so a re-planned tail matches the plan it replaces row for row.
    jitter = lambda s: float(np.exp(rng.normal(0.0, s)))  # noqa: E731
    k_in = style.k_inplane * (style.firm_inplane_factor if firm else 1.0) * jitter(0.08)
    k_n = style.k_normal * (style.firm_normal_factor if firm else 1.0) * jitter(0.08)
    k_rot = style.k_rot * (style.firm_rot_factor if firm else 1.0) * jitter(0.08)
    k_free = style.k_free * jitter(0.08)
    force = (style.force_firmly if firm else style.force_normally) + rng.normal(0.0, 0.3)
    speed = style.stroke_speed * (style.firm_speed_factor if firm else 1.0) * jitter(0.08)
    side = -1.0 if rng.random() < 0.5 else 1.0  # which end of the mark the strokes start from
    v_off = rng.normal(0.0, 0.004)
    sweep_sign = float(rng.choice([-1.0, 1.0]))
    phases = rng.uniform(0.0, 2.0 * np.pi, 6)

    order = [Phase.HOLD, Phase.APPROACH, Phase.PRE_CONTACT, Phase.CONTACT, Phase.WIPING, Phase.RETRACT]
    starts = {}
    acc = 0.0
    for ph in order[:4]:
        starts[ph] = acc
        acc += PHASE_DURATIONS[ph]
    t_wipe = starts[Phase.WIPING] = acc
    cu, cv = mark_center_uv
    amp = mark_size_uv[0] / 2 + style.stroke_overshoot
    pass_s = 2.0 * amp / speed  # one half stroke over the mark
    max_passes = max(1, int((duration_s - fixed) / pass_s + 1e-9))
    n_max = int(round((t_wipe + max_passes * pass_s + PHASE_DURATIONS[Phase.RETRACT]) / dt))
    # Physiological tremor (8-12 Hz band), small.
    sos = butter(2, [8.0, 12.0], btype="bandpass", fs=1.0 / dt, output="sos")
    tremor_all = sosfilt(sos, rng.standard_normal((n_max + 2000, 3)), axis=0)[2000:]
    tremor_all *= style.tremor_std / max(float(tremor_all.std()), 1e-12)
    tremor_all[:, 2] *= 0.5

    start = np.asarray(start_uvw, dtype=float)
    above = np.array([cu + side * amp, cv + v_off, 0.04])
    touch = np.array([above[0], above[1], -0.002])
    hover = np.array([above[0], above[1], PRE_CONTACT_HOVER])
    sweep_v = min(0.3 * mark_size_uv[1], 0.012)

    def wipe_uv(tw):
        u = cu + side * amp * np.cos(np.pi * tw / pass_s)
        v = cv + v_off + sweep_sign * sweep_v * np.sin(np.pi * tw / (3.4 * pass_s)) ** 2
        return u, v

    def build(n_passes: int) -> dict:
        d = dict(PHASE_DURATIONS)
        d[Phase.WIPING] = n_passes * pass_s
        starts[Phase.RETRACT] = t_wipe + d[Phase.WIPING]
        n = int(round((starts[Phase.RETRACT] + d[Phase.RETRACT]) / dt))
        t = np.arange(n) * dt
        phase = np.full(n, int(Phase.RETRACT), dtype=np.int64)
        for ph in reversed(order):
            phase[t < starts[ph] + d[ph]] = int(ph)
        pos = np.empty((n, 3))
        for ph, a, b in ((Phase.HOLD, start, start), (Phase.APPROACH, start, above), (Phase.CONTACT, touch, touch)):
            m = phase == int(ph)
            s = min_jerk((t[m] - starts[ph]) / d[ph])
            pos[m] = a + s[:, None] * (b - a)
        # Pre-contact: down to just above the board, then a slow guarded final approach.
        m = phase == int(Phase.PRE_CONTACT)
        tp = (t[m] - starts[Phase.PRE_CONTACT]) / d[Phase.PRE_CONTACT]
        fast = PRE_CONTACT_FAST
        pos[m] = above + min_jerk(tp / fast)[:, None] * (hover - above)
        slow = tp > fast
        pos[np.nonzero(m)[0][slow]] = hover + np.clip((tp[slow] - fast) / (1.0 - fast), 0.0, 1.0)[:, None] * (touch - hover)
        # Wiping: whole passes, so the last one ends at rest at a turning point.
        m = phase == int(Phase.WIPING)
        pos[m, 0], pos[m, 1] = wipe_uv(t[m] - t_wipe)
        pos[m, 2] = touch[2]
        end_wipe = np.array([*wipe_uv(d[Phase.WIPING]), touch[2]])
        m = phase == int(Phase.RETRACT)
        s = min_jerk((t[m] - starts[Phase.RETRACT]) / RETRACT_MOVE_S)
        pos[m] = end_wipe + s[:, None] * (start - end_wipe)
        tremor = tremor_all[:n]
        pos += tremor
        vel = np.gradient(pos - tremor, dt, axis=0)

        # Impedance schedule: free-space stiffness, blending into the contact stiffness.
        blend = 0.4
        c0 = starts[Phase.CONTACT] - 0.3
        c1 = starts[Phase.RETRACT]
        contact_w = min_jerk((t - c0) / blend) * (1.0 - min_jerk((t - c1) / blend))
        K = np.empty((n, 6))
        K[:, 0] = k_free + contact_w * (k_in - k_free)
        K[:, 1] = k_free + contact_w * (style.v_over_u * k_in - k_free)
        K[:, 2] = k_free + contact_w * (k_n - k_free)
        K[:, 3:6] = k_rot * (1.0 + 0.3 * contact_w)[:, None]
        mod = 1.0 + style.modulation * np.sin(2.0 * np.pi * style.modulation_hz * t[:, None] + phases[None, :])
        K *= mod
        D = np.empty((n, 6))
        D[:, :3] = 2.0 * style.zeta * np.sqrt(K[:, :3] * style.hand_mass)
        D[:, 3:] = 2.0 * style.zeta * np.sqrt(K[:, 3:] * style.hand_inertia)

        f_target = np.zeros(n)
        m = phase == int(Phase.CONTACT)
        f_target[m] = force * min_jerk((t[m] - starts[Phase.CONTACT]) / (0.8 * d[Phase.CONTACT]))
        m = phase == int(Phase.WIPING)
        f_target[m] = force * (1.0 + 0.04 * np.sin(2.0 * np.pi * 0.3 * t[m] + phases[0]))
        force_loop = (phase == int(Phase.CONTACT)) | (phase == int(Phase.WIPING))
        return {"intent_uvw": pos, "intent_vel": vel, "K": K, "D": D, "force": f_target,
                "force_loop": force_loop, "phase": phase}

    return HandPlan(
        R_intent=np.asarray(R_intent, float), referent=referent, manner=manner, wiping_start_s=t_wipe,
        pass_s=pass_s, n_passes=max_passes, _build=build, **build(max_passes),
    )


class OperatorHand:
    """Per-cycle hand wrench from a :class:`HandPlan`, with the felt-force depth loop.

    ``wrench`` returns the wrench the hand applies to the leader at its TCP, on board axes
    ``[F_u, F_v, F_n, T_u, T_v, T_n]`` (N, N m).
    """

    MAX_DEPTH = 0.08  # m, the deepest the operator will aim below the surface
    MAX_CORRECTION = np.array([0.03, 0.03, 0.005, 0.3, 0.3, 0.3])  # m, rad (no wind-up)
    RETRACT_TAU = 0.15  # s, how fast the hand lets the depth go when retracting

    def __init__(self, plan: HandPlan, style: OperatorStyle, R_board: np.ndarray, dt: float) -> None:
        self.plan = plan
        self.style = style
        self.dt = dt
        self.R_bT = np.ascontiguousarray(R_board.T)
        self.R_intent = plan.R_intent
        self.depth = 0.0  # m, intended depth adjustment along -n (>= 0)
        self.felt = 0.0  # N, perceived push into the board
        self._a_felt = 1.0 - np.exp(-2.0 * np.pi * style.perception_hz * dt)
        self._decay = np.exp(-dt / self.RETRACT_TAU)
        self._c = [0.0] * 6  # the correction, board axes: m, rad
        self._ki_dt = style.correction_rate * dt
        self._depth_rate = self.dt * self.style.depth_gain
        # Per-cycle work on Python floats (6-vectors: cheaper than numpy calls, same IEEE operations).
        self._Rb = tuple(float(x) for x in self.R_bT.ravel())
        self._max_corr = tuple(float(x) for x in self.MAX_CORRECTION)
        self._F = np.zeros(6)
        self._rows: np.ndarray | None = None
        self._rows_of: tuple = ()

    @property
    def correction(self) -> np.ndarray:
        """The operator's accumulated pose correction (6,) on board axes (m, rad); a copy."""
        return np.array(self._c)

    def _plan_rows(self) -> np.ndarray:
        """Rows (N, 20) ``[intent_uvw, intent_vel, K, D, force, force_loop]`` of the current plan
        (rebuilt when the plan's arrays are replaced)."""
        plan = self.plan
        src = (plan.intent_uvw, plan.intent_vel, plan.K, plan.D, plan.force, plan.force_loop)
        if len(self._rows_of) != len(src) or any(a is not b for a, b in zip(src, self._rows_of)):
            self._rows = np.column_stack(src).astype(float)
            self._rows_of = src
        return self._rows

    def wrench(self, k: int, p_b: np.ndarray, R_l: np.ndarray, v_b: np.ndarray, p_seen: np.ndarray) -> np.ndarray:
        """Hand wrench (6,) at sample ``k`` given the leader TCP position ``p_b`` (3,) in board
        coordinates, orientation ``R_l`` (3, 3) base frame, twist ``v_b`` (6,) on board axes,
        and the eraser (follower TCP) position the operator sees, ``p_seen`` (3,) board
        coordinates. The returned array is reused by the next call."""
        plan = self.plan
        rows = self._rows
        src = self._rows_of
        if (rows is None or plan.intent_uvw is not src[0] or plan.intent_vel is not src[1] or plan.K is not src[2]
                or plan.D is not src[3] or plan.force is not src[4] or plan.force_loop is not src[5]):
            rows = self._plan_rows()
        iu0, iu1, iu2, iv0, iv1, iv2, K0, K1, K2, K3, K4, K5, D0, D1, D2, D3, D4, D5, f_k, in_loop = rows[k].tolist()
        p0, p1, p2 = p_b.tolist()
        e0 = iu0 - p0
        e1 = iu1 - p1
        e2 = iu2 - p2 - self.depth
        # np.dot: the BLAS call of ``@``, same bits, less overhead
        (_, E01, E02), (E10, _, E12), (E20, E21, _) = np.dot(self.R_intent, R_l.T).tolist()
        r0 = 0.5 * (E21 - E12)
        r1 = 0.5 * (E02 - E20)
        r2 = 0.5 * (E10 - E01)
        b00, b01, b02, b10, b11, b12, b20, b21, b22 = self._Rb
        e3 = b00 * r0 + b01 * r1 + b02 * r2
        e4 = b10 * r0 + b11 * r1 + b12 * r2
        e5 = b20 * r0 + b21 * r1 + b22 * r2
        # The operator slowly corrects where it sees the eraser is off the plan (integral
        # action; not the depth while pressing, the felt force governs that).
        s0, s1, s2 = p_seen.tolist()
        c = self._c
        ki = self._ki_dt
        c0 = c[0] + ki * (iu0 - s0)
        c1 = c[1] + ki * (iu1 - s1)
        c2 = c[2] if in_loop else c[2] + ki * (iu2 - s2)
        c3 = c[3] + ki * e3
        c4 = c[4] + ki * e4
        c5 = c[5] + ki * e5
        m0, m1, m2, m3, m4, m5 = self._max_corr  # clip to [-max, max], as np.clip
        c0 = -m0 if c0 < -m0 else (m0 if c0 > m0 else c0)
        c1 = -m1 if c1 < -m1 else (m1 if c1 > m1 else c1)
        c2 = -m2 if c2 < -m2 else (m2 if c2 > m2 else c2)
        c3 = -m3 if c3 < -m3 else (m3 if c3 > m3 else c3)
        c4 = -m4 if c4 < -m4 else (m4 if c4 > m4 else c4)
        c5 = -m5 if c5 < -m5 else (m5 if c5 > m5 else c5)
        c[0], c[1], c[2], c[3], c[4], c[5] = c0, c1, c2, c3, c4, c5
        w0, w1, w2, w3, w4, w5 = v_b.tolist()
        F2 = K2 * (e2 + c2) + (iv2 - w2) * D2
        F = self._F
        F[0] = K0 * (e0 + c0) + (iv0 - w0) * D0
        F[1] = K1 * (e1 + c1) + (iv1 - w1) * D1
        F[2] = F2
        F[3] = K3 * (e3 + c3) + (0.0 - w3) * D3
        F[4] = K4 * (e4 + c4) + (0.0 - w4) * D4
        F[5] = K5 * (e5 + c5) + (0.0 - w5) * D5
        # Felt push into the board; the depth loop from contact on, let go on retract.
        self.felt += self._a_felt * (-F2 - self.felt)
        if in_loop:
            self.depth += self._depth_rate * (f_k - self.felt)
            if self.depth < 0.0:
                self.depth = 0.0
            elif self.depth > self.MAX_DEPTH:
                self.depth = self.MAX_DEPTH
        else:
            self.depth *= self._decay
        return F

    def look(self, k: int, remaining: float) -> bool:
        """The operator looks at the instructed mark at sample ``k`` and sees ``remaining``, the
        fraction of its ink left. Once it is clean during the wiping, the wiping ends at the end of
        the pass under way; returns True when that re-planned the rows from there on."""
        plan = self.plan
        if plan.seen_clean_s is not None or plan.phase[k] != Phase.WIPING or not remaining < CLEAN_FRACTION:
            return False
        plan.seen_clean_s = k * self.dt
        plan.ended_by = "clean"
        return plan.end_wiping(k * self.dt)

    def equilibrium_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """Current offset of the hand's equilibrium from the plan: translation (3,) m and
        rotation vector (3,) rad, both on board axes (depth loop and corrections)."""
        c = self._c
        return np.array([c[0], c[1], c[2] - self.depth]), np.array(c[3:])
