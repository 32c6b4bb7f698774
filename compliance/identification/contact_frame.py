"""Contact frame of a wiping demonstration: the plane swept by in-contact follower positions.

SVD of the centred firm-contact positions: ``z`` (normal) is the right singular vector of the
smallest singular value, oriented so the mean contact force along it is positive (the tool
pushes along +z); ``x`` is the principal stroke direction (largest singular value), ``y = z x x``.
``contact_R_base`` has the axes as rows, so ``v_contact = contact_R_base @ v_base``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ContactFrame", "ContactFrameError", "fit_contact_frame", "rotate_wrench", "rotate_pose_error"]


class ContactFrameError(ValueError):
    """No well-defined contact plane; ``reason`` says why."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class ContactFrame:
    """``contact_R_base`` (3, 3) rows = contact axes in base coordinates; ``origin`` (3,) m the
    centroid of the firm-contact positions; ``planarity`` = s3 / s1; ``singular_values`` (3,);
    ``n_points`` firm-contact samples used."""

    contact_R_base: np.ndarray
    origin: np.ndarray
    planarity: float
    singular_values: np.ndarray
    n_points: int

    @property
    def normal(self) -> np.ndarray:
        """Unit normal (3,) in the base frame (the contact z axis)."""
        return self.contact_R_base[2]

    def to_dict(self) -> dict:
        return {"contact_R_base": self.contact_R_base.tolist(), "origin": self.origin.tolist(),
                "planarity": self.planarity, "singular_values": self.singular_values.tolist(),
                "n_points": self.n_points}


def fit_contact_frame(
    positions: np.ndarray,
    forces: np.ndarray,
    *,
    firm_force: float = 8.0,
    max_planarity: float = 0.15,
    max_normal_ambiguity: float = 0.5,
    min_points: int = 50,
    min_extent: float = 1e-3,
    min_normal_force_fraction: float = 0.1,
) -> ContactFrame:
    """Fit the contact frame.

    Args:
        positions: follower TCP positions (N, 3) m, base frame.
        forces: estimated contact forces (N, 3) N, base frame (tool on environment).
        firm_force: samples with ``|f| > firm_force`` are used.
        max_planarity: reject when ``s3 / s1`` exceeds it (a blob, not a plane).
        max_normal_ambiguity: reject when ``s3 / s2`` exceeds it (a line: the normal is any
            direction perpendicular to it).
        min_points, min_extent: reject with fewer firm samples, or a stroke RMS extent ``s1 /
            sqrt(n)`` below ``min_extent`` m.
        min_normal_force_fraction: reject when ``|mean(f . n)| < fraction * mean(|f|)`` (the
            normal's orientation would be arbitrary).

    Raises:
        ContactFrameError: with the reason; a degenerate frame is never returned.
    """
    p = np.asarray(positions, dtype=float)
    f = np.asarray(forces, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions: expected shape (N, 3), found {p.shape}")
    if f.shape != p.shape:
        raise ValueError(f"forces: expected shape {p.shape} (as positions), found {f.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(f))):
        raise ValueError("positions, forces: expected finite values")
    fn = np.linalg.norm(f, axis=1)
    firm = fn > firm_force
    n = int(firm.sum())
    if n < min_points:
        raise ContactFrameError(f"only {n} samples with |f| > {firm_force} N (firm contact), need >= {min_points}")
    pc = p[firm] - p[firm].mean(0)
    _, s, vt = np.linalg.svd(pc, full_matrices=False)
    extent = s[0] / np.sqrt(n)
    if extent < min_extent:
        raise ContactFrameError(f"firm-contact positions barely move (RMS extent {extent * 1e3:.3g} mm < "
                                f"{min_extent * 1e3:.3g} mm): no plane is swept")
    planarity = float(s[2] / s[0])
    if planarity > max_planarity:
        raise ContactFrameError(f"planarity s3/s1 = {planarity:.3f} > {max_planarity}: the contact positions "
                                "are not planar enough to define a surface")
    ambiguity = float(s[2] / s[1]) if s[1] > 0 else 1.0
    if ambiguity > max_normal_ambiguity:
        raise ContactFrameError(f"s3/s2 = {ambiguity:.3f} > {max_normal_ambiguity}: the contact positions lie "
                                "on a line, so the surface normal is not determined")
    z = vt[2]
    fz = float(np.mean(f[firm] @ z))
    if abs(fz) < min_normal_force_fraction * float(fn[firm].mean()):
        raise ContactFrameError(f"mean contact force along the normal ({fz:.3g} N) is below "
                                f"{min_normal_force_fraction} of the mean |f| ({fn[firm].mean():.3g} N): "
                                "the normal's orientation is undetermined")
    if fz < 0:
        z = -z
    x = vt[0]
    if x[np.argmax(np.abs(x))] < 0:  # fix the stroke axis sign deterministically
        x = -x
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return ContactFrame(contact_R_base=R, origin=p[firm].mean(0), planarity=planarity,
                        singular_values=s, n_points=n)


def rotate_wrench(contact_R_base: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotate both 3-blocks of (N, 6) base-frame vectors (wrenches, pose errors, twists) into the
    contact frame; returns (N, 6)."""
    w = np.asarray(w, dtype=float)
    if w.ndim != 2 or w.shape[1] != 6:
        raise ValueError(f"w: expected shape (N, 6), found {w.shape}")
    R = np.asarray(contact_R_base, dtype=float)
    return np.hstack([w[:, :3] @ R.T, w[:, 3:] @ R.T])


rotate_pose_error = rotate_wrench
