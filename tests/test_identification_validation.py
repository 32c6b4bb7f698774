"""Label-validation numerics against exact answers: per-episode stiffness, manner signal, pooled
wrench error, and the labels against hand, coupling and series stiffness."""

import numpy as np
import pytest

from compliance.identification.stats import cohens_d, mann_whitney
from compliance.identification.validation import (
    EpisodeSources,
    compare_sources,
    contact_coverage,
    contact_noise_floor,
    coupling_stiffness,
    episode_sources,
    episode_stiffness,
    hand_stiffness_matrix,
    in_phases,
    label_force_median,
    manner_signal,
    pooled_stage_rmse,
    rotate_stiffness,
    series_stiffness,
    tcp_jacobians,
)
from compliance.identification.wrench import STAGES, WrenchStages
from compliance.robot_model import Fr3Model

K_Q = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _spd(rng, n=6) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def test_episode_stiffness_is_the_masked_geometric_mean():
    log_k = np.log(np.array([[100.0, 10.0, 1.0, 5.0, 5.0, 5.0],
                             [400.0, 20.0, 2.0, 5.0, 5.0, 5.0],
                             [9e9, 40.0, 4.0, 5.0, 5.0, 5.0]]))
    mask = np.array([[1, 1, 1, 0, 1, 0], [1, 0, 1, 0, 1, 0], [0, 1, 1, 0, 1, 0]], bool)
    k = episode_stiffness(log_k, mask)
    np.testing.assert_allclose(k[[0, 1, 2, 4]], [200.0, 20.0, 2.0, 5.0], rtol=1e-12)
    assert np.isnan(k[3]) and np.isnan(k[5])
    with pytest.raises(ValueError, match="mask"):
        episode_stiffness(log_k, mask[:2])


def test_phase_selection_and_coverage():
    phase = np.array([0, 1, 3, 3, 4, 4, 5])[:, None]
    assert in_phases(phase).tolist() == [False, False, True, True, True, True, False]
    assert in_phases(phase, [6, 2, 0]).tolist() == [False, True, False]
    with pytest.raises(ValueError, match=r"index"):
        in_phases(phase, [7])
    mask = np.zeros((4, 6), bool)
    mask[:, 0] = [1, 1, 0, 1]
    mask[:, 2] = [0, 1, 1, 1]
    cov = contact_coverage(mask, np.array([True, True, True, False]))
    np.testing.assert_allclose(cov, [2 / 3, 0, 2 / 3, 0, 0, 0])
    assert np.isnan(contact_coverage(mask, np.zeros(4, bool))).all()


def test_manner_signal_matches_the_statistics_on_logs():
    e = np.e
    k = np.full((6, 6), np.nan)
    k[:, 0] = [e ** 4, e ** 5, e ** 6, e, e ** 2, e ** 3]  # firm, firm, firm, normal, normal, normal
    k[:, 1] = [2.0, 2.0, 2.0, 1.0, np.nan, 1.0]  # zero pooled SD: no d; NaN episodes dropped
    rows = manner_signal(k, ["firmly"] * 3 + ["normally"] * 3)
    assert [r["axis"] for r in rows] == ["x", "y", "z", "rx", "ry", "rz"]
    x, y, z = rows[0], rows[1], rows[2]
    assert x["gmean_firmly"] == pytest.approx(e ** 5) and x["gmean_normally"] == pytest.approx(e ** 2)
    assert x["cohens_d"] == pytest.approx(cohens_d([4, 5, 6], [1, 2, 3])) == pytest.approx(3.0)
    assert x["mann_whitney_p"] == pytest.approx(mann_whitney([4, 5, 6], [1, 2, 3])[1])
    assert (y["n_firmly"], y["n_normally"]) == (3, 2) and np.isnan(y["cohens_d"])
    assert z["n_firmly"] == 0 and np.isnan(z["gmean_firmly"])
    with pytest.raises(ValueError, match="manners"):
        manner_signal(k, ["firmly"] * 5 + ["hard"])


def _stages(raw: np.ndarray) -> WrenchStages:
    return WrenchStages(raw=raw, payload=raw + 1.0, session_bias=raw + 2.0, rff=raw + 3.0, bias=np.zeros(6),
                        applied={})


def test_pooled_stage_rmse_weighs_every_sample_alike():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 6)), rng.normal(size=(9, 6))
    ta, tb = rng.normal(size=(5, 6)), rng.normal(size=(9, 6))
    sa, sb = rng.uniform(size=5) < 0.6, np.ones(9, bool)
    sa[0] = True
    out = pooled_stage_rmse([(_stages(a), ta, sa), (_stages(b), tb, sb), (_stages(b), tb, np.zeros(9, bool))])
    for s, offset in zip(("raw", "payload", "session_bias", "rff"), (0.0, 1.0, 2.0, 3.0)):
        err = np.concatenate([(a + offset - ta)[sa], (b + offset - tb)[sb]])
        np.testing.assert_allclose(out[s], np.sqrt((err ** 2).mean(0)), rtol=1e-12)
    assert set(out) == set(STAGES)
    assert pooled_stage_rmse([(_stages(a), ta, np.zeros(5, bool))]) is None


def test_coupling_stiffness_of_a_decoupled_arm_is_the_joint_stiffness():
    J = np.zeros((1, 6, 7))
    J[0, :, :6] = np.eye(6)
    np.testing.assert_allclose(coupling_stiffness(J, K_Q)[0], np.diag(K_Q[:6]), atol=1e-9)
    # The same arm seen from a frame turned 90 deg about z: x and y (and rx and ry) swap.
    R = _rot_z(np.pi / 2)
    K = rotate_stiffness(coupling_stiffness(J, K_Q), R)[0]
    np.testing.assert_allclose(np.diag(K), [600, 600, 600, 250, 600, 150], atol=1e-9)
    with pytest.raises(ValueError, match="k_q"):
        coupling_stiffness(J, K_Q[:6])
    with pytest.raises(ValueError, match="singular"):
        coupling_stiffness(np.zeros((1, 6, 7)), K_Q)


def test_coupling_stiffness_of_the_fr3_is_its_static_equilibrium():
    """A TCP force f deflects the joints by K_q^-1 J^T f and the TCP by J K_q^-1 J^T f: K_c maps it back."""
    model = Fr3Model(tcp_offset=0.1)
    q = np.array([[0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8], [0.2, 0.1, -0.1, -1.8, 0.1, 1.9, 0.6]])
    J = tcp_jacobians(model, q)
    assert J.shape == (2, 6, 7)
    np.testing.assert_allclose(J[1], model.tcp_jacobian(q[1]))
    K = coupling_stiffness(J, K_Q)
    f = np.array([3.0, -2.0, 5.0, 0.3, -0.1, 0.2])
    for m in range(2):
        dx = J[m] @ ((J[m].T @ f) / K_Q)
        np.testing.assert_allclose(K[m] @ dx, f, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(K[m], K[m].T, rtol=1e-9, atol=1e-6)


def test_series_stiffness():
    rng = np.random.default_rng(3)
    A, B = _spd(rng)[None], _spd(rng)[None]
    np.testing.assert_allclose(series_stiffness(A, B)[0], np.linalg.inv(np.linalg.inv(A[0]) + np.linalg.inv(B[0])),
                               rtol=1e-9)
    ka = np.diag([100.0, 300.0, 0.0, 20.0, 20.0, 0.0])[None]
    kb = np.diag([300.0, 300.0, 500.0, 20.0, 5.0, 1.0])[None]
    np.testing.assert_allclose(np.diag(series_stiffness(ka, kb)[0]), [75.0, 150.0, 0.0, 10.0, 4.0, 0.0], atol=1e-12)


def test_hand_stiffness_in_the_contact_frame():
    k = np.array([[400.0, 200.0, 500.0, 30.0, 10.0, 20.0]])
    np.testing.assert_allclose(hand_stiffness_matrix(k, np.eye(3))[0], np.diag(k[0]))
    # contact x = board v, contact y = -board u: the in-plane diagonals swap.
    K = hand_stiffness_matrix(k, _rot_z(-np.pi / 2))[0]
    np.testing.assert_allclose(np.diag(K), [200, 400, 500, 10, 30, 20], atol=1e-9)
    with pytest.raises(ValueError, match="k_board"):
        hand_stiffness_matrix(-k, np.eye(3))


def test_episode_sources_on_a_constructed_episode():
    """Decoupled arm (J = [I | 0]), board = contact frame turned 90 deg about the normal, constant hand.

    Contact x is board v; K_c = diag(K_q[:6]) in the base frame, which here is the board frame."""
    M = 5
    J = np.zeros((M, 6, 7))
    J[:, :, :6] = np.eye(6)
    base_R_board = np.eye(3)
    contact_R_base = _rot_z(-np.pi / 2)  # contact x = base y, contact y = -base x
    hand_board = np.tile([400.0, 200.0, 500.0, 30.0, 10.0, 20.0], (M, 1))
    hand_contact = np.array([200.0, 400.0, 500.0, 10.0, 30.0, 20.0])
    coupling_contact = np.array([600.0, 600.0, 600.0, 250.0, 600.0, 150.0])
    series = hand_contact * coupling_contact / (hand_contact + coupling_contact)
    log_k = np.log(np.tile([150.0, 300.0, 100.0, 5.0, 5.0, 5.0], (M, 1)))
    log_k[0, 0] = np.log(600.0)  # label K_x over the mask: gmean(600, 150, 150) at rows 0, 1, 2
    mask = np.zeros((M, 6), bool)
    mask[:3, 0] = True
    mask[:, 1] = mask[:, 2] = True
    src = episode_sources(log_k, mask, contact_R_base, hand_k_board=hand_board, base_R_board=base_R_board,
                          jacobian=J, k_q=K_Q)
    np.testing.assert_allclose(src.label[:3], [(600 * 150 * 150) ** (1 / 3), 300.0, 100.0], rtol=1e-12)
    np.testing.assert_allclose(src.hand[:3], hand_contact[:3], rtol=1e-12)
    np.testing.assert_allclose(src.coupling[:3], coupling_contact[:3], rtol=1e-9)
    np.testing.assert_allclose(src.series[:3], series[:3], rtol=1e-9)
    assert np.isnan(src.label[3:]).all() and np.isnan(src.hand[3:]).all()
    with pytest.raises(ValueError, match="label rows"):
        episode_sources(log_k, mask, contact_R_base, hand_k_board=hand_board[:4], base_R_board=base_R_board,
                        jacobian=J, k_q=K_Q)


def test_compare_sources_tells_which_stiffness_the_labels_follow():
    """Labels = half the hand's stiffness on x (slope 1), blind to it on y; the coupling is constant."""
    hand = np.array([200.0, 300.0, 450.0, 800.0])
    eps = []
    for h, wobble in zip(hand, (1.0, 1.1, 0.9, 1.0)):
        label = np.full(6, np.nan)
        label[0], label[1], label[2] = 0.5 * h, 100.0 * wobble, 50.0
        hk = np.array([h, h, h, 20.0, 20.0, 20.0])
        coupling = np.array([1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0])
        eps.append(EpisodeSources(label=label, hand=hk, coupling=coupling, series=hk * coupling / (hk + coupling)))
    rows = {r["axis"]: r for r in compare_sources(eps)}
    x, y, z = rows["x"], rows["y"], rows["z"]
    assert x["n"] == 4 and x["corr_hand"] == pytest.approx(1.0) and x["slope_hand"] == pytest.approx(1.0)
    assert x["ratio_hand"] == pytest.approx(0.5)
    assert x["ratio_coupling"] == pytest.approx(np.exp(np.mean(np.log(0.5 * hand / 1000.0))))
    assert np.isnan(x["corr_coupling"]) and np.isnan(x["slope_coupling"])  # no spread in the coupling
    assert x["hand"] == pytest.approx(np.exp(np.log(hand).mean()))
    assert abs(y["corr_hand"]) < 0.5 and abs(y["slope_hand"]) < 0.2
    assert np.isnan(z["corr_hand"]) and z["slope_hand"] == pytest.approx(0.0, abs=1e-12)  # constant labels
    assert rows["rx"]["n"] == 0 and np.isnan(rows["rx"]["ratio_hand"])
    with pytest.raises(ValueError, match="episodes"):
        compare_sources([])


def _decode(png: bytes) -> np.ndarray:
    import io

    from PIL import Image

    assert png[:4] == b"\x89PNG"
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def test_labels_vs_sources_figure_draws_a_row_per_source_and_manner_colours():
    from compliance.evaluation.figures import labels_vs_sources

    rng = np.random.default_rng(0)
    label, hand = rng.uniform(100, 900, (6, 6)), rng.uniform(100, 900, (6, 6))
    red, blue = (0xC0, 0x39, 0x2B), (0x2E, 0x6F, 0xB0)
    near = lambda img, rgb: int((np.abs(img - np.asarray(rgb)).max(-1) <= 30).sum())  # noqa: E731
    one = _decode(labels_vs_sources(label, {"hand": hand}, ["firmly"] * 6))
    two = _decode(labels_vs_sources(label, {"hand": hand, "series": 0.5 * hand}, ["firmly"] * 3 + ["normally"] * 3))
    assert near(one, red) > 200 and near(one, blue) == 0
    assert near(two, red) > 200 and near(two, blue) > 200
    assert two.shape[0] > 1.6 * one.shape[0]  # one row of axes per source


def test_within_group_correlation_removes_what_the_groups_share():
    """Across manners label and hand rise together; within each manner the label moves against the hand."""
    hand = np.exp([0.0, 1.0, 2.0, 3.0, 0.5, 2.5])
    label = np.exp([0.2, 0.0, 2.2, 2.0, 0.1, 2.1])
    manners = ["normally", "normally", "firmly", "firmly", "normally", "firmly"]
    eps = [EpisodeSources(label=np.full(6, lk), hand=np.full(6, h), coupling=np.full(6, 1e3), series=np.full(6, h))
           for lk, h in zip(label, hand)]
    x = compare_sources(eps, groups=manners)[0]
    assert x["corr_hand"] > 0.85
    assert x["corr_hand_within"] == pytest.approx(-1.0)
    assert np.isnan(x["corr_coupling_within"])
    assert "corr_hand_within" not in compare_sources(eps)[0]
    assert np.isnan(compare_sources(eps[:3], groups=manners[:3])[0]["corr_hand_within"])  # 3 - 2 groups < 2
    with pytest.raises(ValueError, match="groups"):
        compare_sources(eps, groups=manners[:2])


def test_label_force_median_in_the_contact_frame():
    R = _rot_z(-np.pi / 2)  # contact x = base y
    w1 = np.array([[0.0, 2.0, -5.0, 0, 0, 0], [0.0, -4.0, 7.0, 0, 0, 0], [0.0, 100.0, 1.0, 0, 0, 0]])
    m1 = np.zeros((3, 6), bool)
    m1[:2, 0] = m1[:, 2] = True
    w2 = np.array([[0.0, 6.0, 3.0, 0, 0, 0]])
    m2 = np.zeros((1, 6), bool)
    m2[0, 0] = True
    med = label_force_median([(m1, R, w1), (m2, R, w2)])
    assert med[0] == pytest.approx(4.0)  # |2|, |-4|, |6|; the unmasked 100 N is left out
    assert med[2] == pytest.approx(5.0)  # |-5|, |7|, |1|
    assert np.isnan(med[[1, 3, 4, 5]]).all()
    assert np.isnan(label_force_median([])).all()
    with pytest.raises(ValueError, match="mask"):
        label_force_median([(m1[:2], R, w1)])
    np.testing.assert_array_equal(contact_noise_floor([0.7, 0.4, 0.5, 0.3, 0.4, 0.2]), [0.7] * 3 + [0.4] * 3)
