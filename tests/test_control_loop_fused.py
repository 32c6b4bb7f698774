"""The fused VariableImpedanceLoop.step against the step-by-step composition of its public parts.

The loop skips re-validation, works on Python floats between gate, shaper and law and reads the
pinocchio frame through cached views; the reference below is the plain composition
SafetyGate.filter_target -> StiffnessShaper.step -> CartesianImpedanceController.compute on
seeded random inputs (refused jumps, non-finite targets, clipped stiffness, vetoes included).
"""

import numpy as np
import pinocchio as pin
import pytest

from compliance.control import (
    CartesianImpedanceController,
    ImpedanceConfig,
    SafetyGate,
    ShapingConfig,
    StiffnessShaper,
    VariableImpedanceLoop,
    contact_to_base_stiffness,
    diagonal_gains,
)
from compliance.robot_model import Q_HOME, Fr3Model

K0 = np.array([300.0, 300.0, 300.0, 20.0, 20.0, 20.0])
R_TILT = pin.exp3(np.array([0.3, -0.5, 0.8]))


@pytest.fixture(scope="module")
def fr3():
    return Fr3Model(tcp_offset=0.1)


class ReferenceLoop:
    """The cycle composed from public calls only (what VariableImpedanceLoop.step must equal)."""

    def __init__(self, fr3, R, mode, impedance=None, shaping=None):
        self.ctrl = CartesianImpedanceController(fr3, impedance)
        self.shaper = StiffnessShaper(shaping)
        self.gate = SafetyGate()
        self.R, self.mode = R, mode

    def reset(self, q, k0):
        self.ctrl.reset(q)
        self.shaper.reset(k0)
        self.gate.reset(self.ctrl.current_pose(q), self.shaper.k)

    def step(self, q, dq, x_eq, k_contact, f_est, xd_eq):
        decision = self.gate.filter_target(x_eq, k_contact)
        prev = self.ctrl.last
        if prev is None:
            k = self.shaper.step(decision.k)
        else:
            ed = -prev.xd if xd_eq is None else xd_eq - prev.xd
            to_contact = np.kron(np.eye(2), self.R.T)
            k = self.shaper.step(decision.k, to_contact @ prev.pose_error, to_contact @ ed)
        K = contact_to_base_stiffness(k, self.R)
        K_sent, frac = diagonal_gains(K)
        if self.mode == "full":
            K_sent = K
        # The held rotation itself: near |rotvec| = pi, exp3(log3(R)) is only good to ~1e-9.
        p_eq, R_eq = self.gate.held_position_rotation
        T_eq = np.eye(4)
        T_eq[:3, :3], T_eq[:3, 3] = R_eq, p_eq
        tau = self.ctrl.compute(q, dq, T_eq, K_sent, xd_eq)
        stopped = self.gate.check_force(f_est)
        return tau, k, K_sent, frac, decision, stopped


CASES = {
    "diagonal, identity frame": dict(R=np.eye(3), mode="diagonal"),
    "diagonal, tilted frame": dict(R=R_TILT, mode="diagonal"),
    "full, tilted frame": dict(R=R_TILT, mode="full"),
    "diagonal, tilted, xd_eq": dict(R=R_TILT, mode="diagonal", xd=True),
    "diagonal, limits and max_abs cap": dict(
        R=R_TILT,
        mode="diagonal",
        big=True,
        impedance=ImpedanceConfig(torque_limits=np.full(7, 3.0), nullspace_cap_mode="max_abs", nullspace_cap=0.5),
    ),
    "diagonal, dynamic projector": dict(R=np.eye(3), mode="diagonal", impedance=ImpedanceConfig(nullspace_projector="dynamic")),
    "diagonal, per-axis tank": dict(
        R=R_TILT, mode="diagonal", big=True, shaping=ShapingConfig(tank_mode="per_axis", tank_initial=0.0, tank_max=1e-4)
    ),
    "diagonal, atomic tank": dict(R=np.eye(3), mode="diagonal", big=True, shaping=ShapingConfig(tank_initial=0.0, tank_max=1e-4)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_fused_step_matches_composition_of_parts(fr3, case):
    cfg = CASES[case]
    imp, shp = cfg.get("impedance"), cfg.get("shaping")
    loop = VariableImpedanceLoop(fr3, impedance=imp, shaping=shp, stiffness_mode=cfg["mode"])
    loop.reset(Q_HOME, k0=K0, base_R_contact=cfg["R"])
    ref = ReferenceLoop(fr3, cfg["R"], cfg["mode"], impedance=imp, shaping=shp)
    ref.reset(Q_HOME, K0)
    x0 = fr3.tcp_pose(Q_HOME)
    rng = np.random.default_rng(7)
    seen = {"refused": 0, "clipped": 0, "vetoed": 0, "rate": 0, "stopped": 0}
    for i in range(400):
        q = Q_HOME + rng.normal(0, 0.02, 7)
        dq = rng.normal(0, 0.3, 7)
        x = x0 + rng.normal(0, 0.2 if cfg.get("big") else 0.003, 6)
        if i % 97 == 5:
            x = x + 1.0  # a jump: refused, the held target is used
        if i % 131 == 7:
            x[2] = np.nan
        k = np.exp(np.log(K0) + rng.normal(0, 1.0, 6))
        if i % 53 == 3:
            k[1] = -1.0
        xd = rng.normal(0, 0.05, 6) if cfg.get("xd") else None
        f = rng.normal(0, 15, 6)
        tau = loop.step(q, dq, x, k, f_est=f, xd_eq=xd)
        tau_r, k_r, K_r, frac_r, dec_r, stopped_r = ref.step(q, dq, x, k, f, xd)
        np.testing.assert_allclose(tau, tau_r, rtol=0, atol=1e-10)
        last = loop.last
        np.testing.assert_allclose(last.tau, tau_r, rtol=0, atol=1e-10)
        np.testing.assert_allclose(last.k_applied, k_r, rtol=1e-12)
        np.testing.assert_allclose(last.K_base, K_r, rtol=1e-12, atol=1e-9)
        assert last.dropped_fraction == pytest.approx(frac_r, rel=1e-9, abs=1e-7)  # diagonal_gains: sqrt of a rounding-level difference near 0
        assert last.stopped == stopped_r
        g = last.gate
        assert (g.accepted, g.k_clipped, g.reason) == (dec_r.accepted, dec_r.k_clipped, dec_r.reason)
        np.testing.assert_allclose(g.x_eq, dec_r.x_eq, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(g.k, dec_r.k)
        a, b = loop.controller.last, ref.ctrl.last
        for name in ("x", "xd", "pose_error_raw", "pose_error", "wrench", "tau_task", "tau_coriolis", "tau_null", "tau_desired", "tau"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-9, err_msg=name)
        for name in ("translation_clipped", "rotation_clipped", "nullspace_capped", "torque_limited", "rate_limited"):
            assert getattr(a, name) == getattr(b, name), name
        s, sr = loop.shaper.last, ref.shaper.last
        np.testing.assert_allclose(s.k_limited, sr.k_limited, rtol=1e-12)
        np.testing.assert_array_equal(s.vetoed, sr.vetoed)
        assert s.energy == pytest.approx(sr.energy, rel=1e-9, abs=1e-15)
        assert s.cost == pytest.approx(sr.cost, rel=1e-9, abs=1e-15)
        assert s.refill == pytest.approx(sr.refill, rel=1e-9, abs=1e-15)
        seen["refused"] += not g.accepted
        seen["clipped"] += g.k_clipped
        seen["vetoed"] += bool(s.vetoed.any())
        seen["rate"] += a.rate_limited
        seen["stopped"] += last.stopped
    assert loop.gate.n_refused == ref.gate.n_refused and loop.gate.n_k_clipped == ref.gate.n_k_clipped
    assert loop.gate.peak_force == pytest.approx(ref.gate.peak_force, rel=1e-12)
    np.testing.assert_allclose(loop.shaper.log().k_applied, ref.shaper.log().k_applied, rtol=1e-12)
    # The inputs reach the branches the fast path shortcuts.
    assert seen["refused"] > 0 and seen["clipped"] > 0 and seen["rate"] > 0 and seen["stopped"] > 0
    if "tank" in case:
        assert seen["vetoed"] > 0


def test_diagnostics_arrays_are_fresh_each_cycle(fr3):
    """Nothing handed out in one cycle's diagnostics is overwritten by the next (cached views stay inside)."""
    loop = VariableImpedanceLoop(fr3)
    loop.reset(Q_HOME, k0=K0, base_R_contact=R_TILT)
    x0 = fr3.tcp_pose(Q_HOME)
    rng = np.random.default_rng(3)
    kept = []
    for _ in range(5):
        q = Q_HOME + rng.normal(0, 0.05, 7)
        tau = loop.step(q, rng.normal(0, 0.3, 7), x0 + rng.normal(0, 0.01, 6), K0 * 1.5, f_est=np.zeros(6))
        c, s = loop.controller.last, loop.shaper.last
        arrays = [tau, loop.last.tau, loop.last.k_applied, loop.last.K_base, loop.last.gate.x_eq, loop.last.gate.k]
        arrays += [getattr(c, f) for f in ("x", "xd", "pose_error_raw", "pose_error", "wrench", "tau_task", "tau_coriolis", "tau_null", "tau_desired", "tau")]
        arrays += [s.k_target, s.k_limited, s.k_applied, s.vetoed]
        kept.append([(a, a.copy()) for a in arrays])
    for cycle in kept:
        for a, snapshot in cycle:
            np.testing.assert_array_equal(a, snapshot)
    x_tcp = loop.controller.last.x
    np.testing.assert_allclose(x_tcp, fr3.tcp_pose(q), atol=1e-12)


def test_fused_step_keeps_input_errors(fr3):
    loop = VariableImpedanceLoop(fr3)
    loop.reset(Q_HOME, k0=K0)
    x0 = fr3.tcp_pose(Q_HOME)
    loop.step(Q_HOME, np.zeros(7), x0, K0)
    with pytest.raises(ValueError, match=r"q: expected finite values"):
        loop.step(np.full(7, np.nan), np.zeros(7), x0, K0)
    with pytest.raises(ValueError, match=r"dq: expected shape \(7,\)"):
        loop.step(Q_HOME, np.zeros(6), x0, K0)
    with pytest.raises(ValueError, match=r"k: expected shape \(6,\)"):
        loop.step(Q_HOME, np.zeros(7), x0, K0[:5])
    with pytest.raises(ValueError, match=r"xd_eq: expected shape \(6,\)"):
        loop.step(Q_HOME, np.zeros(7), x0, K0, xd_eq=np.zeros(1))
    with pytest.raises(ValueError, match=r"edot: expected finite values"):
        loop.step(Q_HOME, np.zeros(7), x0, K0, xd_eq=np.full(6, np.nan))
    with pytest.raises(ValueError, match=r"f_est: expected shape"):
        loop.step(Q_HOME, np.zeros(7), x0, K0, f_est=np.zeros(4))
