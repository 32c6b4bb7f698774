"""Per-demonstration labels: a synthetic bilateral demonstration with known contact-frame K."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from compliance.identification.contact_frame import ContactFrame
from compliance.identification.labels import (
    K_BOUNDS,
    ComplianceLabels,
    extract_labels,
    labels_from_recording,
    pose6_from_pose7,
    pose_error,
)
from compliance.identification.stiffness import fit_stiffness
from compliance.session import Phase, SessionKind, SessionMetadata, SessionRecording, SessionSpec
from hardware.fake import FakeRig

FS = 1000.0
SIGMA_F = np.array([0.726, 0.418, 0.461, 0.275, 0.434, 0.155])
K1 = np.array([200.0, 300.0, 500.0, 10.0, 15.0, 20.0])
K2 = np.array([600.0, 150.0, 900.0, 30.0, 8.0, 50.0])
T_CONTACT, T_SWITCH, T_END = 2.0, 5.0, 8.0
R_CB = Rotation.from_euler("xz", [40, 25], degrees=True).as_matrix().T  # rows: contact axes in base
ORIGIN = np.array([0.45, -0.1, 0.35])


def _demo(seed=0):
    """Leader/follower poses [p, rotvec] and the base-frame wrench of a wiping demonstration."""
    rng = np.random.default_rng(seed)
    n = int(T_END * FS)
    t = np.arange(n) / FS
    contact = t >= T_CONTACT
    k = np.where((t < T_SWITCH)[:, None], K1, K2)
    e_c = np.zeros((n, 6))
    e_dot_c = np.zeros((n, 6))
    amp = np.array([0.01, 0.01, 0.004, 0.06, 0.06, 0.06])
    for i in range(6):
        for _ in range(3):
            a, w, ph = amp[i] * rng.uniform(0.3, 1.0), 2 * np.pi * rng.uniform(0.7, 3.0), rng.uniform(0, 2 * np.pi)
            e_c[:, i] += a * np.sin(w * t + ph)
            e_dot_c[:, i] += a * w * np.cos(w * t + ph)
    e_c[:, 2] += 0.02  # pre-load: ~4-18 N pushing into the board
    e_c[:, 3:] += 0.08
    f_c = k * e_c + 2 * np.sqrt(k) * e_dot_c + 0.05 * rng.standard_normal((n, 6))
    f_c[~contact] = 0.1 * rng.standard_normal((int((~contact).sum()), 6))
    # Follower strokes on the board, longest along the contact x axis.
    a = 0.1 * np.sin(2 * np.pi * 0.5 * t)
    b = 0.03 * np.sin(2 * np.pi * 0.13 * t)
    p_f = ORIGIN + (np.stack([a, b, 1e-5 * rng.standard_normal(n)], 1) @ R_CB)
    p_f[~contact] += np.array([0.0, 0.0, 0.05])
    r_f = np.array([np.pi - 0.1, 0.05, 0.02]) + 0.05 * np.sin(2 * np.pi * 0.3 * t)[:, None] * [0, 1, 0]
    e_b = np.hstack([e_c[:, :3] @ R_CB, e_c[:, 3:] @ R_CB])
    p_l = p_f + e_b[:, :3]
    r_l = (Rotation.from_rotvec(e_b[:, 3:]) * Rotation.from_rotvec(r_f)).as_rotvec()
    wrench = np.hstack([f_c[:, :3] @ R_CB, f_c[:, 3:] @ R_CB])
    return dict(t=t, x_l=np.hstack([p_l, r_l]), x_f=np.hstack([p_f, r_f]), wrench=wrench, k=k, e_c=e_c,
                e_dot_c=e_dot_c, f_c=f_c)


@pytest.fixture(scope="module")
def demo():
    return _demo()


@pytest.fixture(scope="module")
def labels(demo):
    # a pure spring: the stroke-reversal reason (a friction effect) is tested on its own below
    return extract_labels(demo["t"], demo["x_l"], demo["x_f"], demo["wrench"], sigma_f=SIGMA_F, reversal_speed=None)


def test_pose_error_convention():
    rng = np.random.default_rng(0)
    x = np.hstack([rng.standard_normal((5, 3)), Rotation.random(5, random_state=1).as_rotvec()])
    d = np.hstack([rng.standard_normal((5, 3)) * 0.01, rng.standard_normal((5, 3)) * 0.1])
    R_f = Rotation.from_rotvec(x[:, 3:])
    x_eq = np.hstack([x[:, :3] + d[:, :3], (Rotation.from_rotvec(d[:, 3:]) * R_f).as_rotvec()])
    np.testing.assert_allclose(pose_error(x_eq, x), d, atol=1e-12)
    # log(R_eq R^T) equals R log(R^T R_eq).
    local = (R_f.inv() * Rotation.from_rotvec(x_eq[:, 3:])).as_rotvec()
    np.testing.assert_allclose(R_f.apply(local), d[:, 3:], atol=1e-12)


def test_pose6_from_pose7():
    rv = Rotation.random(4, random_state=2)
    p7 = np.hstack([np.ones((4, 3)), rv.as_quat()])
    np.testing.assert_allclose(pose6_from_pose7(p7)[:, 3:], rv.as_rotvec(), atol=1e-12)
    with pytest.raises(ValueError, match="unit quaternions"):
        pose6_from_pose7(np.hstack([np.ones((4, 3)), 2 * rv.as_quat()]))


def test_contact_frame_recovered(labels):
    R = labels.contact_R_base
    assert R[2] @ R_CB[2] > 1 - 1e-6
    assert abs(R[0] @ R_CB[0]) > 1 - 1e-3  # stroke statistics, not exact
    assert labels.planarity < 0.01


@pytest.fixture(scope="module")
def labels_true_frame(demo):
    fr = ContactFrame(R_CB, ORIGIN, 0.0, np.ones(3), 1)
    return extract_labels(demo["t"], demo["x_l"], demo["x_f"], demo["wrench"], sigma_f=SIGMA_F, contact_frame=fr,
                          reversal_speed=None)


def _segments(t, win=0.3):
    return np.where(t - win >= T_SWITCH, 2, np.where((t - win >= T_CONTACT) & (t < T_SWITCH), 1, 0))


def test_recovers_known_stiffness_in_contact(labels_true_frame):
    lab = labels_true_frame
    np.testing.assert_array_equal(lab.contact_R_base, R_CB)
    seg = _segments(lab.t)
    for s, K in ((1, K1), (2, K2)):
        rows = seg == s
        m = lab.mask[rows]
        assert m.mean(0).min() > 0.8  # most in-contact labels identifiable on every axis
        err = np.abs(lab.log_k[rows] - np.log(K))
        assert np.all(err[m] < 0.05), err[m].max()
        assert np.all(np.median(np.where(m, err, 0), axis=0) < 0.01)
    free = lab.t < T_CONTACT
    assert not lab.mask[free].any()
    assert not lab.mask_terms["contact"][free].any()


def test_fitted_frame_labels_on_normal_axes(labels):
    # The fitted in-plane axes are ~0.03 rad off (stroke statistics), which mixes the in-plane
    # stiffnesses a little; the normal axes depend only on the (accurate) normal.
    seg = _segments(labels.t)
    for s, K in ((1, K1), (2, K2)):
        rows = seg == s
        for ax in (2, 5):
            m = labels.mask[rows, ax]
            assert m.mean() > 0.8
            assert np.abs(labels.log_k[rows, ax][m] - np.log(K[ax])).max() < 0.05


def test_matches_direct_fit_in_true_frame(demo, labels_true_frame):
    fit = fit_stiffness(demo["e_c"], np.gradient(demo["e_c"], 1 / FS, axis=0), demo["f_c"], fs=FS, k_bounds=K_BOUNDS)
    np.testing.assert_allclose(labels_true_frame.log_k, fit.log_k, atol=1e-8)
    np.testing.assert_allclose(labels_true_frame.cond, fit.cond, rtol=1e-6)


def test_frame_index_aligns_to_samples(demo, labels):
    t = demo["t"]
    np.testing.assert_array_equal(labels.t, t[labels.frame_index])
    grid = t[0] + 0.299 + np.arange(labels.t.size) / 30.0
    assert np.abs(labels.t - grid).max() <= 0.5 / FS + 1e-12
    assert labels.log_k.shape == labels.mask.shape == labels.d.shape == labels.cond.shape == (labels.t.size, 6)
    assert np.all(np.isfinite(labels.log_k)) and np.all(np.isfinite(labels.d))
    lo, hi = K_BOUNDS
    assert np.all(labels.log_k >= np.log(lo) - 1e-12) and np.all(labels.log_k <= np.log(hi) + 1e-12)


def test_sigma_f_carried_into_contact_frame(demo, labels):
    R = labels.contact_R_base
    expected = np.concatenate([np.sqrt((R**2) @ SIGMA_F[:3] ** 2), np.sqrt((R**2) @ SIGMA_F[3:] ** 2)])
    np.testing.assert_allclose(labels.sigma_f, expected)
    big = extract_labels(demo["t"], demo["x_l"], demo["x_f"], demo["wrench"], sigma_f=np.full(6, 1e3),
                         sigma_f_frame="contact")
    np.testing.assert_array_equal(big.sigma_f, np.full(6, 1e3))
    assert not big.mask.any() and np.array_equal(big.log_k, labels.log_k)


def test_npz_roundtrip(tmp_path, labels):
    labels.save_npz(tmp_path / "labels.npz")
    back = ComplianceLabels.load_npz(tmp_path / "labels.npz")
    for k, v in labels.to_dict().items():
        np.testing.assert_array_equal(back.to_dict()[k], v)
    assert back.damping == "critical" and back.mask.dtype == bool


def _recording(demo):
    n = demo["t"].size
    phase = np.full((n, 1), float(Phase.WIPING))
    phase[:1000] = Phase.HOLD

    def p7(x):
        return np.hstack([x[:, :3], Rotation.from_rotvec(x[:, 3:]).as_quat()])

    spec = SessionSpec("demo-op0-left-firmly-e00", SessionKind.DEMONSTRATION, 0, operator="op0", referent="left",
                       manner="firmly")
    return SessionRecording(SessionMetadata(spec, FakeRig().settings, "0"), demo["t"],
                            {"leader.pose": p7(demo["x_l"]), "follower.pose": p7(demo["x_f"]), "phase": phase,
                             "truth.contact_wrench": demo["wrench"]}, {}, True)


def test_labels_from_recording(demo, labels):
    rec = _recording(demo)
    lab = labels_from_recording(rec, sigma_f=SIGMA_F, wrench_source="truth", reversal_speed=None)
    np.testing.assert_allclose(lab.log_k, labels.log_k, atol=1e-9)
    np.testing.assert_array_equal(lab.mask, labels.mask)
    lab2 = labels_from_recording(rec, sigma_f=SIGMA_F, wrench=demo["wrench"], damping="free")
    assert lab2.damping == "free"
    with pytest.raises(ValueError, match="estimator"):
        labels_from_recording(rec, sigma_f=SIGMA_F)


def test_labels_from_a_recording_with_skipped_cycles(demo, labels):
    """A real arm's clock skips the cycles its host missed: labels fit on the uniform grid, indexed back."""
    rec = _recording(demo)
    keep = np.ones(rec.n_samples, bool)
    keep[2000:7000:9] = False  # about 11 % of the cycles lost, in runs of one
    keep[4000:4003] = False  # and one 4 ms gap
    jittered = SessionRecording(rec.metadata, rec.t[keep], {k: v[keep] for k, v in rec.channels.items()}, {}, True)
    lab = labels_from_recording(jittered, sigma_f=SIGMA_F, wrench_source="truth", reversal_speed=None)
    assert lab.frame_index.max() < jittered.n_samples
    np.testing.assert_array_equal(lab.t, jittered.t[lab.frame_index])
    np.testing.assert_allclose(lab.t, labels.t, atol=1e-3)  # the same 30 Hz label times
    both = lab.mask & labels.mask
    assert both.sum() > 0.9 * labels.mask.sum()
    np.testing.assert_allclose(lab.log_k[both], labels.log_k[both], atol=0.05)


def test_validation(demo):
    with pytest.raises(ValueError, match=r"wrench: expected shape \(8000, 6\)"):
        extract_labels(demo["t"], demo["x_l"], demo["x_f"], demo["wrench"][:, :3], sigma_f=SIGMA_F)
    t = demo["t"].copy()
    t[4000:] += 0.1
    with pytest.raises(ValueError, match="uniform sampling"):
        extract_labels(t, demo["x_l"], demo["x_f"], demo["wrench"], sigma_f=SIGMA_F)
    with pytest.raises(ValueError, match="sigma_f_frame"):
        extract_labels(demo["t"], demo["x_l"], demo["x_f"], demo["wrench"], sigma_f=SIGMA_F, sigma_f_frame="tool")


def test_fake_rig_demonstration_end_to_end():
    from compliance.identification.wrench import WrenchEstimator
    from compliance.robot_model import Fr3Model
    from hardware.fake import FakeRig, FakeRigConfig, MemorySink

    rig = FakeRig(FakeRigConfig(seed=0))
    rig.connect()
    sink = MemorySink()
    spec = SessionSpec("demo-op0-left-firmly-e00", SessionKind.DEMONSTRATION, 1, duration_s=6.0, operator="op0",
                       referent="left", manner="firmly", cameras=False)
    rig.record_session(spec, sink)
    rec = sink.to_recording()
    lab = labels_from_recording(rec, sigma_f=SIGMA_F, estimator=WrenchEstimator(Fr3Model(0.0)))
    # The fake pushes straight down on a horizontal plane.
    assert lab.contact_R_base[2] @ np.array([0.0, 0.0, -1.0]) > 1 - 1e-6
    assert lab.frame_index.max() < rec.n_samples and np.all(np.isfinite(lab.log_k))
    wiping = rec["phase"][lab.frame_index, 0] == Phase.WIPING
    assert not lab.mask[rec["phase"][lab.frame_index, 0] <= Phase.PRE_CONTACT].any()
    assert lab.mask_terms["contact"][wiping].mean() > 0.9


def test_stroke_reversal_masks_exactly_the_windows_that_straddle_one(demo):
    from compliance.identification.mask import stroke_reversal

    fr = ContactFrame(R_CB, ORIGIN, 0.0, np.ones(3), 1)
    with_rev = extract_labels(demo["t"], demo["x_l"], demo["x_f"], demo["wrench"], sigma_f=SIGMA_F, contact_frame=fr)
    without = extract_labels(demo["t"], demo["x_l"], demo["x_f"], demo["wrench"], sigma_f=SIGMA_F, contact_frame=fr,
                             reversal_speed=None)
    v_c = np.gradient(demo["x_f"][:, :3], 1 / FS, axis=0) @ R_CB.T
    end, w = with_rev.frame_index, int(round(0.3 * FS))
    # slow reference: a window straddles a reversal when it moves faster than 5 mm/s both ways
    ref = np.zeros((end.size, 6), bool)
    for i, e in enumerate(end):
        seg = v_c[e - w + 1:e + 1]
        for a in (0, 1):
            ref[i, a] = (seg[:, a] > 0.005).any() and (seg[:, a] < -0.005).any()
    np.testing.assert_array_equal(stroke_reversal(v_c, end, w), ref)
    assert ref[:, 0].any() and not ref[:, 2:].any()
    np.testing.assert_array_equal(with_rev.mask, without.mask & ~ref)
    np.testing.assert_array_equal(with_rev.mask_terms["no_reversal"], ~ref)
