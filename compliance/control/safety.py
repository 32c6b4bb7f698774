"""Safety gates between a target stream (policy, labels, operator) and the impedance controller.

:class:`SafetyGate` checks every target before it reaches the controller:

* stiffness: clipped to the realizable range (50..1500 N/m, 5..100 N m/rad); a non-finite or
  non-positive stiffness refuses the whole target;
* pose: a non-finite pose, or a jump from the last accepted target above 0.3 m in position or
  90 degrees in orientation, is refused; the gate then holds the last accepted target (pose and
  stiffness) and reports the reason. Targets are compared with the last *accepted* one, so after
  a refused jump the stream must come back near the held target to be accepted again;
* contact force: :meth:`SafetyGate.check_force` raises a protective stop flag (latched until
  :meth:`SafetyGate.reset`) when the estimated contact force norm exceeds 40 N. The gate only
  reports it: the caller ends the rollout safely (e.g. holds the current pose at low stiffness).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from compliance.control.rotations import as_position_rotation
from compliance.control.shaping import K_MAX, K_MIN

__all__ = ["SafetyConfig", "GateDecision", "SafetyGate"]

_PI_SQ = (math.pi - 1e-6) ** 2


@dataclass
class SafetyConfig:
    """Thresholds of :class:`SafetyGate` (SI units)."""

    k_min: np.ndarray = field(default_factory=lambda: K_MIN.copy())
    k_max: np.ndarray = field(default_factory=lambda: K_MAX.copy())
    max_translation_jump: float = 0.3
    """Largest accepted position change between consecutive targets (m)."""
    max_rotation_jump: float = math.pi / 2
    """Largest accepted orientation change between consecutive targets (rad)."""
    force_limit: float = 40.0
    """Protective stop above this estimated contact force norm (N)."""

    def validate(self) -> None:
        lo = np.asarray(self.k_min, dtype=float)
        hi = np.asarray(self.k_max, dtype=float)
        if lo.shape != (6,) or hi.shape != (6,) or np.any(lo <= 0) or np.any(lo > hi):
            raise ValueError(f"SafetyConfig.k_min/k_max: expected (6,) with 0 < k_min <= k_max, found {lo} and {hi}")
        for name in ("max_translation_jump", "max_rotation_jump", "force_limit"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"SafetyConfig.{name}: expected a finite value > 0, found {v}")


@dataclass(slots=True)
class GateDecision:
    """Outcome of :meth:`SafetyGate.filter_target`."""

    x_eq: np.ndarray
    """Target pose to use, [p, rotvec] (6,) base frame."""
    k: np.ndarray
    """Stiffness to use (6,), inside the realizable range."""
    accepted: bool
    k_clipped: bool
    reason: str | None
    """Why the target was refused (None when accepted)."""


class SafetyGate:
    """Validates targets and watches the contact force (module docstring)."""

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = config if config is not None else SafetyConfig()
        self.config.validate()
        self._k_min = np.asarray(self.config.k_min, dtype=float).copy()
        self._k_max = np.asarray(self.config.k_max, dtype=float).copy()
        self._k_bounds = list(zip(self._k_min.tolist(), self._k_max.tolist()))
        self.reset()

    def reset(self, x_eq: np.ndarray | None = None, k: np.ndarray | None = None) -> None:
        """Clear the stop latch and counters; optionally seed the held target (pose, stiffness (6,))."""
        self._p: np.ndarray | None = None
        self._pl: list[float] | None = None  # self._p as floats, for the jump test
        self._R: np.ndarray | None = None
        self._k: np.ndarray | None = None
        self.stopped = False
        self.stop_reason: str | None = None
        self.n_refused = 0
        self.n_k_clipped = 0
        self.peak_force = 0.0
        if x_eq is not None:
            p, R = as_position_rotation(x_eq, "x_eq")
            self._p, self._R = p, R
            self._pl = p.tolist()
        if k is not None:
            ka = np.asarray(k, dtype=float)
            if ka.shape != (6,) or not np.all(np.isfinite(ka)) or np.any(ka <= 0):
                raise ValueError(f"k: expected (6,) finite positive stiffnesses, found {k!r}")
            self._k = np.clip(ka, self._k_min, self._k_max)

    @property
    def held_target(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The last accepted (pose [p, rotvec] (6,), k (6,)), or None before the first."""
        if self._p is None or self._k is None:
            return None
        return np.concatenate([self._p, pin.log3(self._R)]), self._k.copy()

    def filter_target(self, x_eq: np.ndarray, k: np.ndarray) -> GateDecision:
        """Accept (stiffness clipped) or refuse the target ``(x_eq, k)``.

        ``x_eq`` (4, 4), (6,) [p, rotvec] or (7,) [p, quat xyzw]; ``k`` (6,). A refusal returns the
        held target; before any target was accepted (and without a seed from :meth:`reset`) a
        refusal raises ``ValueError``, as there is nothing safe to hold.
        """
        reason = None
        p = R = None
        xl = None
        if type(x_eq) is np.ndarray and x_eq.shape == (6,):
            xl = x_eq.tolist()
            if not math.isfinite(math.sumprod(xl, xl)):  # overflows where x_eq @ x_eq does
                xl = None
        if xl is not None:
            # Fast path for [p, rotvec], the controller's own form: no parse, no exp/log round trip.
            p = x_eq[:3].copy()
            R = pin.exp3(x_eq[3:])
            rx, ry, rz = xl[3:]
            if rx * rx + ry * ry + rz * rz >= _PI_SQ:  # log3 would pick another, equivalent rotation vector
                xl = None
        else:
            try:
                p, R = as_position_rotation(x_eq, "x_eq")
            except ValueError as err:
                reason = str(err)
        ka = np.asarray(k, dtype=float)
        if reason is None:
            if ka.shape != (6,):
                raise ValueError(f"k: expected shape (6,), found {ka.shape}")
            kl = ka.tolist()
            if not (math.isfinite(sum(kl)) and min(kl) > 0):
                reason = f"k: non-finite or non-positive stiffness {ka}"
        pl = None
        if reason is None and self._p is not None:
            pl = xl[:3] if xl is not None else p.tolist()
            p0x, p0y, p0z = self._pl
            px, py, pz = pl[0] - p0x, pl[1] - p0y, pl[2] - p0z
            jump = math.sqrt(px * px + py * py + pz * pz)
            if jump > self.config.max_translation_jump:
                reason = f"x_eq: position jump {jump:.3f} m > {self.config.max_translation_jump} m"
            else:
                # Angle of R_prev^T R from its trace, tr(A^T B) = sum(A * B); well conditioned near
                # the 90 degree threshold, where the decision is made.
                cos = 0.5 * (float(np.vdot(self._R, R)) - 1.0)
                angle = math.acos(min(1.0, max(-1.0, cos)))
                if angle > self.config.max_rotation_jump:
                    reason = (
                        f"x_eq: orientation jump {math.degrees(angle):.1f} deg > "
                        f"{math.degrees(self.config.max_rotation_jump):.1f} deg"
                    )
        if reason is not None:
            self.n_refused += 1
            if self._p is None or self._k is None:
                raise ValueError(f"SafetyGate: first target refused and no held target to fall back on ({reason})")
            return GateDecision(np.concatenate([self._p, pin.log3(self._R)]), self._k.copy(), False, False, reason)
        # Clip to the bounds on floats (same values as np.clip, a fraction of its call cost).
        k_okl = [lo if v < lo else (hi if v > hi else v) for v, (lo, hi) in zip(kl, self._k_bounds)]
        clipped = k_okl != kl
        self.n_k_clipped += clipped
        k_ok = np.array(k_okl)
        self._p, self._R, self._k = p, R, k_ok
        self._pl = pl if pl is not None else p.tolist()
        if xl is not None:
            x_ok = x_eq.astype(float)  # a copy: [p, rotvec] as given
        else:
            x_ok = np.empty(6)
            x_ok[:3] = p
            x_ok[3:] = pin.log3(R)
        return GateDecision(x_ok, k_ok.copy(), True, clipped, None)

    @property
    def held_position_rotation(self) -> tuple[np.ndarray, np.ndarray]:
        """The held target as position (3,) m and rotation (3, 3), after :meth:`filter_target`
        (read only: the gate's own arrays)."""
        if self._p is None:
            raise RuntimeError("SafetyGate: no target held yet")
        return self._p, self._R

    def check_force(self, f_est: np.ndarray) -> bool:
        """Update the stop latch with an estimated contact wrench (6,) or force (3,) [N]; returns ``stopped``."""
        f = np.asarray(f_est, dtype=float)
        if f.shape not in ((3,), (6,)):
            raise ValueError(f"f_est: expected shape (3,) or (6,), found {f.shape}")
        fx, fy, fz = f.tolist()[:3]
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        if not math.isfinite(fn):
            # An estimator producing NaN is itself a fault: stop.
            fn = math.inf
        self.peak_force = max(self.peak_force, fn)
        if fn > self.config.force_limit and not self.stopped:
            self.stopped = True
            self.stop_reason = f"contact force {fn:.1f} N > {self.config.force_limit} N"
        return self.stopped
