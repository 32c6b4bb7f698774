"""Contact frame by SVD: a known plane is recovered; lines, blobs and weak contact are rejected."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from compliance.identification.contact_frame import ContactFrameError, fit_contact_frame, rotate_wrench

# Board tilted 45 deg about base x; strokes mostly along the board's in-plane u axis.
R_TRUE = Rotation.from_euler("x", 45, degrees=True).as_matrix()
U, V, N = R_TRUE[:, 0], R_TRUE[:, 1], R_TRUE[:, 2]
ORIGIN = np.array([0.5, 0.1, 0.3])


def _strokes(n=4000, seed=0, normal_noise=2e-4, force=12.0, width=0.04):
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 8 * np.pi, n)
    a = 0.12 * np.sin(s)  # stroke
    b = width * np.sin(0.13 * s) + 0.005 * rng.standard_normal(n)
    p = ORIGIN + a[:, None] * U + b[:, None] * V + normal_noise * rng.standard_normal((n, 1)) * N
    f = force * N + rng.standard_normal((n, 3)) * 0.5
    return p, f


def test_recovers_known_plane():
    p, f = _strokes()
    f[:300] = 0.2  # approach: not firm contact
    fr = fit_contact_frame(p, f)
    R = fr.contact_R_base
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    assert fr.normal @ N > 1 - 1e-4  # oriented along the mean contact force
    assert abs(R[0] @ U) > 1 - 1e-3  # principal stroke direction
    assert fr.n_points == 3700
    np.testing.assert_allclose(fr.origin, p[300:].mean(0))
    assert fr.planarity < 0.01
    # Contact-frame z of the force is the normal force.
    fc = rotate_wrench(R, np.hstack([f, np.zeros_like(f)]))
    np.testing.assert_allclose(fc[300:, 2].mean(), 12.0, atol=0.05)


def test_normal_follows_force_direction():
    p, f = _strokes()
    assert fit_contact_frame(p, -f).normal @ N < -1 + 1e-4


def test_rejects_blob_with_reason():
    rng = np.random.default_rng(1)
    p = ORIGIN + 0.05 * rng.standard_normal((2000, 3))
    f = np.tile(12.0 * N, (2000, 1))
    with pytest.raises(ContactFrameError, match=r"planarity s3/s1 = 0\.\d+ > 0.15") as exc:
        fit_contact_frame(p, f)
    assert "planar" in exc.value.reason


def test_rejects_line_with_reason():
    p, f = _strokes(width=0.0, normal_noise=5e-3)
    p = ORIGIN + (p - ORIGIN) @ np.outer(U, U) + 0.002 * np.random.default_rng(2).standard_normal(p.shape)
    with pytest.raises(ContactFrameError, match="line"):
        fit_contact_frame(p, f)


def test_rejects_weak_or_static_contact():
    p, f = _strokes()
    with pytest.raises(ContactFrameError, match=r"only 0 samples with \|f\| > 8.0 N"):
        fit_contact_frame(p, 0.5 * f / np.linalg.norm(f, axis=1, keepdims=True))
    with pytest.raises(ContactFrameError, match="barely move"):
        fit_contact_frame(np.tile(ORIGIN, (1000, 1)), f[:1000])
    tangential = np.tile(12.0 * U, (p.shape[0], 1))
    with pytest.raises(ContactFrameError, match="orientation is undetermined"):
        fit_contact_frame(p, tangential)


def test_input_validation():
    with pytest.raises(ValueError, match=r"positions: expected shape \(N, 3\)"):
        fit_contact_frame(np.zeros((10, 2)), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="forces: expected shape"):
        fit_contact_frame(np.zeros((10, 3)), np.zeros((9, 3)))
