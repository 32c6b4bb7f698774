"""Stiffness shaping for the variable-impedance controller: log-space rate limit, bounds, energy tank.

Per control cycle (:meth:`StiffnessShaper.step`), for a per-axis stiffness target ``k*`` (6,)
[N/m x3, N m/rad x3] expressed in the contact frame:

1. Tank refill with the power dissipated by the damper over the last cycle,
   ``E <- min(E + dt sum_i d_i edot_i^2, E_max)`` with ``d_i = 2 zeta sqrt(k_i)`` of the applied
   stiffness (passivity bookkeeping of Ferraguti et al. 2013, Schindlbeck and Haddadin 2015).
2. Rate limit in log space from the limiter state ``s``:
   ``s' = s + clip(log k* - s, -gamma dt, gamma dt)`` (gamma = 3 /s).
3. Clamp to the realizable range, ``s' <- clip(s', log k_min, log k_max)`` (50..1500 N/m,
   5..100 N m/rad). The limiter state is kept inside the bounds so that a long out-of-range
   target cannot wind it up and delay the return.
4. Energy tank gate: an increase on axis i costs ``0.5 (k_new,i - k_old,i) e_i^2`` (the extra
   spring energy at the current error). ``tank_mode="atomic"`` (default) applies the whole
   increase vector only if the tank holds the summed cost; ``"per_axis"`` pays axes in index
   order 0..5, each only if the remaining energy covers it. Decreases always pass and neither
   drain nor credit the tank. The tank never goes negative.
5. On a veto the limiter state of the vetoed axes is reset to the applied value, so the next
   step ramps from what the arm actually has.

Every step's target, applied k, tank energy, cost and vetoes are logged (``record=True``).

Frames: the policy and the labels give diagonal K in the contact frame; the controller runs in
the base frame. :func:`contact_to_base_stiffness` gives ``K_base = R diag(k) R^T`` per 3x3 block
and :func:`diagonal_gains` its diagonal (the authors' CRISP stack takes diagonal gains) plus the
dropped off-diagonal fraction ``||offdiag(K_base)||_F / ||K_base||_F``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from compliance.control.rotations import check_rotation

__all__ = [
    "K_MIN",
    "K_MAX",
    "ShapingConfig",
    "ShapingStep",
    "ShapingLog",
    "StiffnessShaper",
    "contact_to_base_stiffness",
    "diagonal_gains",
    "contact_from_base",
]

#: Controller-realizable stiffness bounds [N/m x3, N m/rad x3].
K_MIN = np.array([50.0, 50.0, 50.0, 5.0, 5.0, 5.0])
K_MAX = np.array([1500.0, 1500.0, 1500.0, 100.0, 100.0, 100.0])

_NO_VETO = (False,) * 6


def _vec6(v, name: str, positive: bool = True) -> np.ndarray:
    a = np.broadcast_to(np.asarray(v, dtype=float), (6,)).copy() if np.ndim(v) == 0 else np.asarray(v, dtype=float)
    if a.shape != (6,):
        raise ValueError(f"{name}: expected a scalar or shape (6,), found {a.shape}")
    if not np.all(np.isfinite(a)) or (positive and np.any(a <= 0)):
        raise ValueError(f"{name}: expected finite{' positive' if positive else ''} values, found {a}")
    return a


@dataclass
class ShapingConfig:
    """Settings of :class:`StiffnessShaper`."""

    dt: float = 1e-3
    """Control period (s)."""
    gamma: float | np.ndarray | None = 3.0
    """Log-space rate bound |d log k / dt| (1/s), scalar or (6,); None disables the limiter."""
    k_min: np.ndarray = field(default_factory=lambda: K_MIN.copy())
    k_max: np.ndarray = field(default_factory=lambda: K_MAX.copy())
    tank: bool = True
    """Gate increases with the energy tank."""
    tank_initial: float = 1.0
    """E0 (J)."""
    tank_max: float = 5.0
    """E_max (J)."""
    tank_mode: str = "atomic"
    """"atomic" (whole increase vector or nothing) or "per_axis" (axes paid in index order)."""
    damping_ratio: float = 1.0
    """zeta of the controller's damping d = 2 zeta sqrt(k), used for the refill power."""
    record: bool = True
    """Keep a per-step log."""

    def validate(self) -> None:
        if not self.dt > 0:
            raise ValueError(f"ShapingConfig.dt: expected > 0 s, found {self.dt}")
        if self.gamma is not None:
            _vec6(self.gamma, "ShapingConfig.gamma")
        lo = _vec6(self.k_min, "ShapingConfig.k_min")
        hi = _vec6(self.k_max, "ShapingConfig.k_max")
        if np.any(lo > hi):
            raise ValueError(f"ShapingConfig.k_min: expected <= k_max elementwise, found k_min={lo}, k_max={hi}")
        if not (0 <= self.tank_initial <= self.tank_max):
            raise ValueError(
                f"ShapingConfig.tank_initial: expected 0 <= E0 <= tank_max ({self.tank_max}), found {self.tank_initial}"
            )
        if self.tank_mode not in ("atomic", "per_axis"):
            raise ValueError(f"ShapingConfig.tank_mode: expected 'atomic' or 'per_axis', found {self.tank_mode!r}")
        if not self.damping_ratio >= 0:
            raise ValueError(f"ShapingConfig.damping_ratio: expected >= 0, found {self.damping_ratio}")


@dataclass(slots=True)
class ShapingStep:
    """One shaping step (arrays (6,), contact frame)."""

    k_target: np.ndarray
    k_limited: np.ndarray
    """After rate limit and clamp, before the tank."""
    k_applied: np.ndarray
    cost: float
    """Energy paid this step (J)."""
    refill: float
    """Energy added by dissipation this step before the cap (J)."""
    vetoed: np.ndarray
    """bool (6,): increases refused by the tank."""
    energy: float
    """Tank energy after the step (J)."""


@dataclass
class ShapingLog:
    """Per-step record, arrays stacked over N steps."""

    k_target: np.ndarray  # (N, 6)
    k_applied: np.ndarray  # (N, 6)
    energy: np.ndarray  # (N,) J, after each step
    cost: np.ndarray  # (N,) J
    vetoed: np.ndarray  # (N, 6) bool

    @property
    def n_vetoes(self) -> int:
        """Number of steps with at least one vetoed axis."""
        return int(np.any(self.vetoed, axis=1).sum())


class StiffnessShaper:
    """Rate limit, clamp and energy-tank gating of per-axis stiffness targets (module docstring)."""

    def __init__(self, config: ShapingConfig | None = None) -> None:
        self.config = config if config is not None else ShapingConfig()
        self.config.validate()
        c = self.config
        self._k_min = _vec6(c.k_min, "k_min")
        self._k_max = _vec6(c.k_max, "k_max")
        self._log_min = np.log(self._k_min)
        self._log_max = np.log(self._k_max)
        self._bound_list = None if c.gamma is None else (_vec6(c.gamma, "gamma") * c.dt).tolist()
        self._log_min_list = self._log_min.tolist()
        self._log_max_list = self._log_max.tolist()
        self._two_zeta_dt = 2.0 * c.damping_ratio * c.dt
        self.last: ShapingStep | None = None
        self.reset()

    # ---------------------------------------------------------------------------------------
    def reset(self, k0: np.ndarray | None = None, energy: float | None = None) -> None:
        """Start at stiffness ``k0`` (6,) (clamped to the bounds; default ``k_min``) and tank ``energy`` J (default E0)."""
        k = self._k_min.copy() if k0 is None else np.clip(_vec6(k0, "k0"), self._k_min, self._k_max)
        e = self.config.tank_initial if energy is None else float(energy)
        if not (0 <= e <= self.config.tank_max):
            raise ValueError(f"energy: expected 0 <= E <= {self.config.tank_max} J, found {energy}")
        self._k = k
        self._k_list = k.tolist()
        self._sqrt_k_list = [math.sqrt(v) for v in self._k_list]
        self._state_list = np.log(k).tolist()
        self._energy = e
        self.last = None
        self._log: dict[str, list] = {"k_target": [], "k_applied": [], "energy": [], "cost": [], "vetoed": []}

    @property
    def k(self) -> np.ndarray:
        """Applied stiffness (6,)."""
        return self._k.copy()

    @property
    def energy(self) -> float:
        """Tank energy (J)."""
        return self._energy

    @property
    def limiter_state(self) -> np.ndarray:
        """Rate limiter state, log k (6,)."""
        return np.array(self._state_list)

    # ---------------------------------------------------------------------------------------
    def step(self, k_target: np.ndarray, e: np.ndarray | None = None, edot: np.ndarray | None = None) -> np.ndarray:
        """Shape one cycle's target; returns the applied stiffness (6,).

        Args:
            k_target: requested stiffness (6,) > 0, contact frame [N/m x3, N m/rad x3].
            e: pose error (6,) [m, rad] in the same frame (prices increases); None -> zero.
            edot: error rate (6,) [m/s, rad/s] in the same frame (refills the tank); None -> zero.
        """
        kt = np.asarray(k_target, dtype=float)
        if kt.shape != (6,):
            raise ValueError(f"k_target: expected shape (6,), found {kt.shape}")
        # Six axes: plain float arithmetic is several times faster than numpy on (6,) arrays.
        ktl = kt.tolist()
        if not (min(ktl) > 0 and math.isfinite(sum(ktl))):
            raise ValueError(f"k_target: expected finite positive stiffnesses, found {kt}")
        edl = None
        if self.config.tank and edot is not None:
            ed = np.asarray(edot, dtype=float)
            if ed.shape != (6,):
                raise ValueError(f"edot: expected shape (6,), found {ed.shape}")
            edl = ed.tolist()
        return self._step(kt, ktl, e, edl).copy()

    def _step(self, kt: np.ndarray, ktl: list[float], e, edl: list[float] | None, e_checked: bool = False) -> np.ndarray:
        """:meth:`step` on a checked target: ``kt`` (6,) finite > 0 and the same as floats ``ktl``;
        ``edl`` the error rate as 6 floats (None: no refill). ``e`` is checked here, only when an
        increase is priced, unless ``e_checked`` (then 6 floats). Returns the applied k (6,), the
        array also logged and kept in :attr:`last` (copy it before handing it out)."""
        c = self.config
        k_old = self._k_list
        refill = 0.0
        if edl is not None:
            refill = self._two_zeta_dt * math.sumprod(self._sqrt_k_list, [v * v for v in edl])
            if not math.isfinite(refill):
                raise ValueError(f"edot: expected finite values, found {np.array(edl)}")
            self._energy = min(self._energy + refill, c.tank_max)
        bound = self._bound_list
        state = self._state_list
        log_min = self._log_min_list
        log_max = self._log_max_list
        s_new = []
        k_lim = []
        changed = False
        for i, kti in enumerate(ktl):
            si = math.log(kti)
            if bound is not None:
                lo = state[i] - bound[i]
                if si < lo:
                    si = lo
                else:
                    hi = state[i] + bound[i]
                    if si > hi:
                        si = hi
            lo = log_min[i]
            if si < lo:
                si = lo
            else:
                hi = log_max[i]
                if si > hi:
                    si = hi
            ki = math.exp(si)
            # exp(log k) round-off must not read as a change (an "increase" would be priced and vetoed).
            ko = k_old[i]
            if abs(ki - ko) <= 1e-12 * ko:
                ki = ko
            else:
                changed = True
            s_new.append(si)
            k_lim.append(ki)
        if not changed:
            k_lim = k_old  # same values: keeps the cached square roots
        cost = 0.0
        vetoed = _NO_VETO
        k_new = k_lim
        inc = [a > b for a, b in zip(k_lim, k_old)] if changed else _NO_VETO
        if c.tank and changed and True in inc:
            if e is None:
                e2 = [0.0] * 6
            else:
                e2 = [v * v for v in (e if e_checked else self._vec_list(e, "e"))]
            axis_cost = [0.5 * (k_lim[i] - k_old[i]) * e2[i] if inc[i] else 0.0 for i in range(6)]
            if not math.isfinite(sum(axis_cost)):
                raise ValueError(f"e: expected finite values, found {np.array(e) if e_checked else e}")
            if c.tank_mode == "atomic":
                total = sum(axis_cost)
                if total <= self._energy:
                    cost = total
                else:
                    vetoed = inc
            else:
                vetoed = [False] * 6
                energy = self._energy
                for i in range(6):
                    if not inc[i]:
                        continue
                    if axis_cost[i] <= energy:
                        energy -= axis_cost[i]
                        cost += axis_cost[i]
                    else:
                        vetoed[i] = True
            if True in vetoed:
                k_new = [k_old[i] if vetoed[i] else k_lim[i] for i in range(6)]
                s_new = [math.log(k_old[i]) if vetoed[i] else s_new[i] for i in range(6)]
            self._energy = max(self._energy - cost, 0.0)
        self._state_list = s_new
        if k_new is not k_old:
            self._k_list = k_new
            self._sqrt_k_list = [math.sqrt(v) for v in k_new]
        k_arr = np.array(k_new)
        k_lim_arr = k_arr.copy() if k_lim is k_new else np.array(k_lim)
        vetoed_arr = np.zeros(6, dtype=bool) if vetoed is _NO_VETO else np.array(vetoed, dtype=bool)
        self._k = k_arr
        self.last = ShapingStep(kt, k_lim_arr, k_arr, cost, refill, vetoed_arr, self._energy)
        if c.record:
            log = self._log
            log["k_target"].append(kt)
            log["k_applied"].append(k_arr)
            log["energy"].append(self._energy)
            log["cost"].append(cost)
            log["vetoed"].append(vetoed_arr)
        return k_arr

    @staticmethod
    def _vec_list(v, name: str) -> list[float]:
        a = np.asarray(v, dtype=float)
        if a.shape != (6,):
            raise ValueError(f"{name}: expected shape (6,), found {a.shape}")
        return a.tolist()

    def step_log(self, log_k_target: np.ndarray, e: np.ndarray | None = None, edot: np.ndarray | None = None) -> np.ndarray:
        """:meth:`step` with the target given as log k (6,) (the policy's action space)."""
        return self.step(np.exp(np.asarray(log_k_target, dtype=float)), e, edot)

    def log(self) -> ShapingLog:
        """The per-step record since the last :meth:`reset` (empty arrays if ``record=False``)."""
        L = self._log
        n = len(L["energy"])
        return ShapingLog(
            k_target=np.array(L["k_target"]).reshape(n, 6),
            k_applied=np.array(L["k_applied"]).reshape(n, 6),
            energy=np.array(L["energy"], dtype=float),
            cost=np.array(L["cost"], dtype=float),
            vetoed=np.array(L["vetoed"], dtype=bool).reshape(n, 6),
        )


# -- frames --------------------------------------------------------------------------------------
def contact_to_base_stiffness(k_contact: np.ndarray, base_R_contact: np.ndarray) -> np.ndarray:
    """Base-frame stiffness (6, 6): ``blockdiag(R diag(k_t) R^T, R diag(k_r) R^T)``.

    ``k_contact`` (6,) per-axis stiffness in the contact frame; ``base_R_contact`` (3, 3)
    has the contact axes (x, y in-plane, z normal) as columns in base coordinates.
    """
    k = np.asarray(k_contact, dtype=float)
    if k.shape != (6,):
        raise ValueError(f"k_contact: expected shape (6,), found {k.shape}")
    R = check_rotation(base_R_contact, "base_R_contact")
    K = np.zeros((6, 6))
    K[:3, :3] = (R * k[:3]) @ R.T
    K[3:, 3:] = (R * k[3:]) @ R.T
    return K


def diagonal_gains(K_base: np.ndarray) -> tuple[np.ndarray, float]:
    """Diagonal of ``K_base`` (6,) and the dropped fraction ``||offdiag||_F / ||K||_F`` (0 for K = 0)."""
    K = np.asarray(K_base, dtype=float)
    if K.shape != (6, 6):
        raise ValueError(f"K_base: expected shape (6, 6), found {K.shape}")
    d = np.diag(K).copy()
    total = float(np.sum(K * K))
    off = total - float(d @ d)
    frac = math.sqrt(max(off, 0.0) / total) if total > 0 else 0.0
    return d, frac


def contact_from_base(v_base: np.ndarray, base_R_contact: np.ndarray) -> np.ndarray:
    """Express a base-frame 6-vector (pose error, twist) in the contact frame: R^T per 3-block; (6,)."""
    v = np.asarray(v_base, dtype=float)
    out = np.empty(6)
    out[:3] = v[:3] @ base_R_contact
    out[3:] = v[3:] @ base_R_contact
    return out
