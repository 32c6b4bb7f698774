"""Temporal ensembling of action chunks and the 30 Hz -> 1 kHz policy scheduling around it.

:class:`TemporalEnsembler` blends every buffered chunk's prediction for an action step
(paper Eq. temporal-ensemble)::

    a_hat(t) = sum_i w_i a_i(t) / sum_i w_i

``weighting="newest"`` (the paper's, default): ``w_i = exp(-m age_i(t))`` with ``age_i(t) = t - s_i``
the number of action steps since chunk i was queried at step ``s_i``, so the freshest chunk
dominates. ``weighting="act"``: ACT's own ensembler (Zhao et al. 2023) ranks the chunks covering
``t`` from the oldest (rank 0) and uses ``w_j = exp(-m j)``, so the oldest weighs most.

Actions are blended linearly, rotation vectors included, as the paper does. Caveat: a rotation
vector is discontinuous at a rotation angle of pi (r and -r (2 pi - |r|)/|r| are the same
rotation), so chunks straddling that boundary average to a wrong orientation. ``unwrap=True``
re-expresses every chunk's rotation vector on the branch nearest the newest chunk's before
blending; ``rotation_mode="quaternion"`` instead averages the rotations (Markley's weighted
quaternion mean). Neither matters away from |r| = pi, where all three agree to second order.

:class:`ChunkScheduler` maps 1 kHz control cycles to 30 Hz action steps exactly (integer
arithmetic on the rate ratio) and says when to query (every ``replan_every`` executed steps).
:class:`PolicyRunner` runs the loop deterministically: a query issued at cycle c for action step n
lands in the ensembler at cycle c + L (``latency_cycles``), imitating inference that overlaps
the control loop without threads; between action steps the setpoint is interpolated (linear in
position and log K, slerp or linear on the rotation vector).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np
import pinocchio as pin

from compliance.control.rotations import average_rotvecs, unwrap_rotvec

__all__ = [
    "UncoveredStepError",
    "TemporalEnsembler",
    "SchedulerConfig",
    "ChunkScheduler",
    "RunnerOutput",
    "PolicyRunner",
    "interpolate_action",
]

#: Default rotation-vector slice of the action layout [x_eq (3), rotvec (3), log K (6)].
ROTATION_SLICE = slice(3, 6)


class UncoveredStepError(LookupError):
    """Raised when an action step is asked for that no buffered chunk predicts."""


@dataclass
class _Chunk:
    actions: np.ndarray  # (H, D)
    query_step: int
    start_step: int

    @property
    def end_step(self) -> int:  # exclusive
        return self.start_step + self.actions.shape[0]


class TemporalEnsembler:
    """Buffer of action chunks with recency-weighted blending per action step.

    Args:
        m: weight decay per step of age (1/step), >= 0.
        weighting: "newest" (paper) or "act" (ACT's oldest-first convention).
        rotation_slice: slice of the action holding a rotation vector, or None.
        rotation_mode: "rotvec" (linear, paper) or "quaternion" (weighted quaternion mean).
        unwrap: put rotation vectors on the newest chunk's branch before linear blending.
        max_chunks: keep at most this many (newest) chunks; None keeps all until :meth:`prune`.
    """

    def __init__(
        self,
        m: float = 0.05,
        weighting: str = "newest",
        rotation_slice: slice | None = ROTATION_SLICE,
        rotation_mode: str = "rotvec",
        unwrap: bool = False,
        max_chunks: int | None = None,
    ) -> None:
        if not (m >= 0 and math.isfinite(m)):
            raise ValueError(f"m: expected a finite value >= 0, found {m}")
        if weighting not in ("newest", "act"):
            raise ValueError(f"weighting: expected 'newest' or 'act', found {weighting!r}")
        if rotation_mode not in ("rotvec", "quaternion"):
            raise ValueError(f"rotation_mode: expected 'rotvec' or 'quaternion', found {rotation_mode!r}")
        if rotation_slice is not None:
            n_rot = len(range(*rotation_slice.indices(10**6)))
            if n_rot != 3:
                raise ValueError(f"rotation_slice: expected a slice of 3 entries, found {rotation_slice}")
        if max_chunks is not None and max_chunks < 1:
            raise ValueError(f"max_chunks: expected >= 1 or None, found {max_chunks}")
        self.m = float(m)
        self.weighting = weighting
        self.rotation_slice = rotation_slice
        self.rotation_mode = rotation_mode
        self.unwrap = unwrap
        self.max_chunks = max_chunks
        self._chunks: list[_Chunk] = []
        self._dim: int | None = None
        self._cache: dict[int, np.ndarray] = {}
        self.version = 0
        """Incremented whenever the buffer changes (lets callers cache derived quantities)."""

    # -- buffer ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Drop every chunk."""
        self._chunks.clear()
        self._cache.clear()
        self._dim = None
        self.version += 1

    def add_chunk(self, actions: np.ndarray, query_step: int, start_step: int | None = None) -> None:
        """Buffer a chunk ``actions`` (H, D) queried at action step ``query_step``.

        Row j predicts step ``start_step + j`` (``start_step`` defaults to ``query_step``). Chunks
        must arrive in non-decreasing ``query_step`` order.
        """
        a = np.array(actions, dtype=float)
        if a.ndim != 2 or a.shape[0] < 1:
            raise ValueError(f"actions: expected shape (H, D) with H >= 1, found {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("actions: expected finite values")
        if self._dim is not None and a.shape[1] != self._dim:
            raise ValueError(f"actions: expected D = {self._dim} (as earlier chunks), found {a.shape[1]}")
        if self.rotation_slice is not None and len(range(*self.rotation_slice.indices(a.shape[1]))) != 3:
            raise ValueError(f"actions: D = {a.shape[1]} too small for rotation_slice {self.rotation_slice}")
        qs = int(query_step)
        if self._chunks and qs < self._chunks[-1].query_step:
            raise ValueError(f"query_step: expected >= {self._chunks[-1].query_step} (the last chunk's), found {qs}")
        ss = qs if start_step is None else int(start_step)
        self._dim = a.shape[1]
        self._chunks.append(_Chunk(a, qs, ss))
        if self.max_chunks is not None and len(self._chunks) > self.max_chunks:
            del self._chunks[: len(self._chunks) - self.max_chunks]
        self._cache.clear()
        self.version += 1

    def prune(self, before_step: int) -> int:
        """Drop chunks that predict no step >= ``before_step``; returns how many were dropped."""
        keep = [c for c in self._chunks if c.end_step > before_step]
        dropped = len(self._chunks) - len(keep)
        if dropped:
            self._chunks = keep
            self._cache = {k: v for k, v in self._cache.items() if k >= before_step}
            self.version += 1
        return dropped

    @property
    def n_chunks(self) -> int:
        return len(self._chunks)

    # -- coverage -------------------------------------------------------------------------------
    def covers(self, step: int) -> bool:
        """Whether some buffered chunk predicts action step ``step``."""
        return any(c.start_step <= step < c.end_step for c in self._chunks)

    def covered_steps(self) -> np.ndarray:
        """Sorted action steps (int array) predicted by at least one buffered chunk."""
        if not self._chunks:
            return np.zeros(0, dtype=int)
        return np.unique(np.concatenate([np.arange(c.start_step, c.end_step) for c in self._chunks]))

    # -- blending -------------------------------------------------------------------------------
    def weights(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Query steps (n,) of the chunks covering ``step`` (oldest first) and their normalised weights (n,)."""
        covering = [c for c in self._chunks if c.start_step <= step < c.end_step]
        if not covering:
            raise UncoveredStepError(self._uncovered_message(step))
        qsteps = np.array([c.query_step for c in covering])
        if self.weighting == "newest":
            w = np.exp(-self.m * (step - qsteps).astype(float))
        else:
            w = np.exp(-self.m * np.arange(len(covering), dtype=float))
        return qsteps, w / w.sum()

    def query(self, step: int) -> np.ndarray:
        """Ensembled action (D,) for action step ``step``; raises :class:`UncoveredStepError` if uncovered."""
        hit = self._cache.get(step)
        if hit is not None:
            return hit.copy()
        covering = [c for c in self._chunks if c.start_step <= step < c.end_step]
        if not covering:
            raise UncoveredStepError(self._uncovered_message(step))
        _, w = self.weights(step)
        A = np.stack([c.actions[step - c.start_step] for c in covering])
        rs = self.rotation_slice
        if rs is not None and self.unwrap and len(covering) > 1:
            A[:, rs] = unwrap_rotvec(A[:, rs], A[-1, rs])
        out = w @ A
        if rs is not None and self.rotation_mode == "quaternion" and len(covering) > 1:
            out[rs] = average_rotvecs(A[:, rs], w)
        self._cache[step] = out
        return out.copy()

    def _uncovered_message(self, step: int) -> str:
        if not self._chunks:
            return f"step {step}: no chunk buffered"
        spans = ", ".join(f"[{c.start_step}, {c.end_step})" for c in self._chunks)
        return f"step {step}: not covered by any buffered chunk (chunks cover {spans})"


# -- scheduling --------------------------------------------------------------------------------------
@dataclass
class SchedulerConfig:
    """Rates and replanning of :class:`ChunkScheduler` / :class:`PolicyRunner`."""

    action_rate_hz: float = 30.0
    control_rate_hz: float = 1000.0
    replan_every: int = 3
    """Query a new chunk every this many executed action steps."""
    latency_cycles: int = 0
    """Control cycles between issuing a query and its chunk entering the ensembler."""
    rotation_interpolation: str = "slerp"
    """"slerp" or "linear" for the rotation vector between action steps."""

    def validate(self) -> None:
        if not (self.action_rate_hz > 0 and self.control_rate_hz >= self.action_rate_hz):
            raise ValueError(
                "SchedulerConfig.action_rate_hz: expected 0 < action_rate_hz <= control_rate_hz, "
                f"found {self.action_rate_hz} and {self.control_rate_hz}"
            )
        if int(self.replan_every) != self.replan_every or self.replan_every < 1:
            raise ValueError(f"SchedulerConfig.replan_every: expected an integer >= 1, found {self.replan_every}")
        if int(self.latency_cycles) != self.latency_cycles or self.latency_cycles < 0:
            raise ValueError(f"SchedulerConfig.latency_cycles: expected an integer >= 0, found {self.latency_cycles}")
        if self.rotation_interpolation not in ("slerp", "linear"):
            raise ValueError(
                f"SchedulerConfig.rotation_interpolation: expected 'slerp' or 'linear', found {self.rotation_interpolation!r}"
            )


class ChunkScheduler:
    """Exact bookkeeping between control cycles (1 kHz) and action steps (30 Hz).

    Action step n spans control cycles ``ceil(n f_c / f_a) .. ceil((n + 1) f_c / f_a) - 1``;
    cycle c belongs to step ``floor(c f_a / f_c)`` at phase ``alpha = c f_a / f_c - n`` in [0, 1).
    """

    def __init__(self, config: SchedulerConfig | None = None) -> None:
        self.config = config if config is not None else SchedulerConfig()
        self.config.validate()
        ratio = Fraction(self.config.action_rate_hz).limit_denominator(10**6) / Fraction(
            self.config.control_rate_hz
        ).limit_denominator(10**6)
        self._num, self._den = ratio.numerator, ratio.denominator

    def action_step(self, cycle: int) -> int:
        """Action step (int) executing at control cycle ``cycle``."""
        return (cycle * self._num) // self._den

    def phase(self, cycle: int) -> tuple[int, float]:
        """(action step n, fraction alpha in [0, 1) of the way from step n to n + 1) at ``cycle``."""
        x = cycle * self._num
        n = x // self._den
        return n, (x - n * self._den) / self._den

    def first_cycle(self, step: int) -> int:
        """First control cycle of action step ``step``."""
        return -((-step * self._den) // self._num)

    def is_step_start(self, cycle: int) -> bool:
        """Whether ``cycle`` is the first control cycle of its action step."""
        return cycle == 0 or self.action_step(cycle) != self.action_step(cycle - 1)

    def phase_and_query(self, cycle: int) -> tuple[int, float, bool]:
        """:meth:`phase` and :meth:`query_due` of ``cycle`` in one call (the runner's per-cycle question)."""
        num, den = self._num, self._den
        x = cycle * num
        n = x // den
        due = (cycle == 0 or ((cycle - 1) * num) // den != n) and n % self.config.replan_every == 0
        return n, (x - n * den) / den, due

    def query_due(self, cycle: int) -> bool:
        """Whether a chunk query is issued at ``cycle`` (step start of every ``replan_every``-th step)."""
        return self.is_step_start(cycle) and self.action_step(cycle) % self.config.replan_every == 0


def interpolate_action(
    a0: np.ndarray, a1: np.ndarray, alpha: float, rotation_slice: slice | None = ROTATION_SLICE, slerp: bool = True
) -> np.ndarray:
    """Action between ``a0`` and ``a1`` (D,) at ``alpha`` in [0, 1]: linear, rotation by slerp if asked."""
    out = a0 + alpha * (a1 - a0)
    if rotation_slice is not None and slerp:
        r0 = a0[rotation_slice]
        R0 = pin.exp3(r0)
        out[rotation_slice] = pin.log3(R0 @ pin.exp3(alpha * pin.log3(R0.T @ pin.exp3(a1[rotation_slice]))))
    return out


@dataclass(slots=True)
class RunnerOutput:
    """One control cycle of :class:`PolicyRunner`."""

    setpoint: np.ndarray
    """Interpolated action (D,) for the controller (e.g. [x_eq (6), log K (6)])."""
    cycle: int
    action_step: int
    alpha: float
    queried: bool
    """A chunk query was issued this cycle."""
    landed: int
    """Chunks that entered the ensembler this cycle."""
    starved: bool
    """The current action step is uncovered; the last setpoint is held."""
    setpoint_rate: np.ndarray | None = None
    """Time derivative (D,) per second of the interpolated setpoint within this action step; its
    rotation slice holds the angular velocity (rad/s, base frame), so ``[:6]`` is the equilibrium
    twist ``xd_eq`` of the impedance law. Zero while the setpoint is held."""


class PolicyRunner:
    """Drives a chunking policy from a 1 kHz loop with deterministic inference latency.

    ``policy(observation) -> (H, D)`` chunk whose row j is the action for step n + j when queried
    at action step n. Call :meth:`tick` once per control cycle; it issues queries when due
    (calling ``observe()`` for the observation), releases chunks after ``latency_cycles``, and
    returns the interpolated setpoint. Until the first chunk lands (or whenever the buffered
    chunks run out) it holds the last setpoint, initially ``hold_action`` from :meth:`reset`.
    """

    def __init__(
        self,
        policy: Callable[[Any], np.ndarray],
        config: SchedulerConfig | None = None,
        ensembler: TemporalEnsembler | None = None,
    ) -> None:
        self.policy = policy
        self.scheduler = ChunkScheduler(config)
        self.config = self.scheduler.config
        self.ensembler = ensembler if ensembler is not None else TemporalEnsembler()
        self._cycle = 0
        self._pending: list[tuple[int, int, np.ndarray]] = []
        self._hold: np.ndarray | None = None
        self._segment: tuple | None = None
        self.n_queries = 0
        self.n_starved = 0

    def reset(self, hold_action: np.ndarray) -> None:
        """Restart at cycle 0, holding ``hold_action`` (D,) (e.g. current pose and K) until a chunk lands."""
        h = np.array(hold_action, dtype=float)
        if h.ndim != 1 or not np.all(np.isfinite(h)):
            raise ValueError(f"hold_action: expected a finite (D,) vector, found shape {h.shape}")
        self._hold = h
        self._cycle = 0
        self._pending.clear()
        self.ensembler.reset()
        self._segment = None
        self.n_queries = 0
        self.n_starved = 0

    @property
    def cycle(self) -> int:
        """The next control cycle :meth:`tick` will run."""
        return self._cycle

    @property
    def pending(self) -> int:
        """Queries issued whose chunks have not landed yet."""
        return len(self._pending)

    def _make_segment(self, n: int) -> tuple:
        """(n, version, a_n, a_{n+1} - a_n or None, R_n, log(R_n^T R_{n+1}) or None, rate or None) for step n.

        ``rate`` (D,) per second is the setpoint's time derivative, constant over the step (None: zero).
        """
        ens = self.ensembler
        try:
            a0 = ens.query(n)
        except UncoveredStepError:
            return (n, ens.version, None, None, None, None, None)
        if not ens.covers(n + 1):
            return (n, ens.version, a0, None, None, None, None)
        a1 = ens.query(n + 1)
        da = a1 - a0
        # d/dt of a0 + alpha da with alpha advancing at the action rate; R(alpha) = R0 exp(alpha w)
        # turns at R0 w per step in the base frame (linear rotation vectors: their rate, small angles).
        rate = da * self.config.action_rate_hz
        rs = ens.rotation_slice
        if rs is None or self.config.rotation_interpolation != "slerp":
            return (n, ens.version, a0, da, None, None, rate)
        R0 = pin.exp3(a0[rs])
        w = pin.log3(R0.T @ pin.exp3(a1[rs]))
        rate[rs] = (R0 @ w) * self.config.action_rate_hz
        return (n, ens.version, a0, da, R0, w, rate)

    def tick(self, observe: Callable[[], Any] | None = None) -> RunnerOutput:
        """Run control cycle :attr:`cycle`; returns its :class:`RunnerOutput` and advances the cycle."""
        if self._hold is None:
            raise RuntimeError("PolicyRunner.tick: call reset(hold_action) first")
        c = self._cycle
        sch = self.scheduler
        n, alpha, due = sch.phase_and_query(c)
        queried = False
        if due:
            chunk = np.asarray(self.policy(observe() if observe is not None else None), dtype=float)
            if chunk.ndim != 2 or chunk.shape[1] != self._hold.shape[0]:
                raise ValueError(f"policy output: expected shape (H, {self._hold.shape[0]}), found {chunk.shape}")
            self._pending.append((c + self.config.latency_cycles, n, chunk))
            self.n_queries += 1
            queried = True
            self.ensembler.prune(n)
        landed = 0
        while self._pending and self._pending[0][0] <= c:
            _, qs, chunk = self._pending.pop(0)
            self.ensembler.add_chunk(chunk, qs)
            landed += 1
        ens = self.ensembler
        starved = False
        seg = self._segment
        if seg is None or seg[0] != n or seg[1] != ens.version:
            seg = self._segment = self._make_segment(n)
        if seg[2] is None:
            starved = True
            self.n_starved += 1
            setpoint = self._hold.copy()
            rate = np.zeros(setpoint.shape[0])
        else:
            _, _, a0, da, R0, w, rate = seg
            setpoint = a0 + alpha * da if da is not None else a0.copy()
            if w is not None and alpha > 0.0:
                setpoint[ens.rotation_slice] = pin.log3(R0.dot(pin.exp3(alpha * w)))
            rate = np.zeros(setpoint.shape[0]) if rate is None else rate.copy()  # fresh per output
            self._hold = setpoint
        self._cycle = c + 1
        return RunnerOutput(setpoint.copy(), c, n, alpha, queried, landed, starved, rate)
