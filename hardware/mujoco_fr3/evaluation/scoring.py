"""Ink removal scored from a fixed scene camera, as in the paper's evaluation.

``removal = 1 - |inked(start) & inked(end)| / |inked(start)|`` over the pixels of the instructed
mark's image region, where ``inked`` is a mask of pixels of that mark's ink colour (red for the
left mark, blue for the right one). Wiping the wrong mark changes none of the instructed mark's
pixels and so earns nothing; ``success = removal >= 0.5``.

Ink colour test (per pixel, scale invariant so shading does not matter): with ``c`` the dominant
channel of the mark's ink colour, ``chroma = (x_c - max(other channels)) / x_c``. The board draws a
cell with ink fraction ``a`` as ``white + a (ink - white)``; a pixel counts as inked when its
chroma exceeds that of ``a = 0.5``, so the pixel score tracks the fraction of cells wiped below half
their ink (the simulator's ink grid gives the truth, :func:`grid_removal`). Rendering (lighting,
gamma) makes the rendered chroma non-linear in the ink, so :class:`SceneScorer` calibrates that
threshold once per mark by rendering the mark at exactly half its ink.

:class:`SceneScorer` renders the rig's ``scene`` camera with the arms hidden
(``render_camera(..., show_arms=False)``): on the real rig the frame is taken after the arm has retracted; hiding it is the
simulated equivalent and costs no simulated time. The mark region is the mark's rectangle
projected through the camera, dilated by a few pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.mujoco_fr3.ink import BOARD_RGB

__all__ = ["InkScore", "SceneScorer", "ink_pixel_mask", "chroma_threshold", "pixel_removal", "grid_removal",
           "SUCCESS_THRESHOLD"]

SUCCESS_THRESHOLD = 0.5


def _chroma(rgb: np.ndarray, channel: int) -> np.ndarray:
    x = np.asarray(rgb, dtype=float)
    others = [i for i in range(3) if i != channel]
    dom = x[..., channel]
    return (dom - np.maximum(x[..., others[0]], x[..., others[1]])) / np.maximum(dom, 1e-6)


def chroma_threshold(ink_rgb, board_rgb=BOARD_RGB, fraction: float = 0.5) -> tuple[int, float]:
    """(dominant channel, chroma of a cell holding ``fraction`` of its ink) for an ink colour (3,) in [0, 1]."""
    ink = np.asarray(ink_rgb, dtype=float)[:3]
    if ink.shape != (3,) or np.any(ink < 0) or np.any(ink > 1):
        raise ValueError(f"ink_rgb: expected 3 values in [0, 1], found {ink_rgb!r}")
    if not 0 < fraction < 1:
        raise ValueError(f"fraction: expected in (0, 1), found {fraction}")
    c = int(np.argmax(ink))
    blend = np.asarray(board_rgb, float) + fraction * (ink - np.asarray(board_rgb, float))
    return c, float(_chroma(blend, c))


def ink_pixel_mask(image: np.ndarray, ink_rgb, *, fraction: float = 0.5, region: np.ndarray | None = None,
                   threshold: float | None = None) -> np.ndarray:
    """Bool (H, W): pixels of ``image`` (H, W, 3) uint8 showing more than ``fraction`` of ``ink_rgb``.

    ``threshold`` overrides the analytic chroma threshold (e.g. one calibrated on the renderer).
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image: expected (H, W, 3) uint8, found {img.shape} {img.dtype}")
    c, thr = chroma_threshold(ink_rgb, fraction=fraction)
    if threshold is not None:
        thr = float(threshold)
    m = _chroma(img.astype(float) / 255.0, c) > thr
    if region is not None:
        if region.shape != m.shape:
            raise ValueError(f"region: expected shape {m.shape}, found {region.shape}")
        m &= region
    return m


def pixel_removal(start: np.ndarray, end: np.ndarray, ink_rgb, *, region: np.ndarray | None = None,
                  fraction: float = 0.5, threshold: float | None = None) -> tuple[float, int]:
    """(fraction of initially inked pixels no longer inked, number initially inked) between two frames."""
    m0 = ink_pixel_mask(start, ink_rgb, fraction=fraction, region=region, threshold=threshold)
    m1 = ink_pixel_mask(end, ink_rgb, fraction=fraction, region=region, threshold=threshold)
    n0 = int(m0.sum())
    if n0 == 0:
        raise ValueError("start: no ink-coloured pixels in the mark region; is the mark in view?")
    return 1.0 - float((m0 & m1).sum()) / n0, n0


def grid_removal(rig, mark: str, threshold: float = 0.5) -> tuple[float, float]:
    """Truth from the simulator's ink grid: (fraction of cells at or below ``threshold`` ink, 1 - mean ink)."""
    ink = rig.ink_cells(mark)
    return float(np.mean(ink <= threshold)), float(1.0 - ink.mean())


@dataclass(frozen=True)
class InkScore:
    """Scores of one rollout: ``removal`` of the instructed mark, ``removal_other`` of the other."""

    referent: str
    removal: float
    removal_other: float
    success: bool
    n_pixels: int
    grid_removal: float
    """Truth: fraction of the instructed mark's cells at or below half their ink."""
    grid_removal_other: float
    grid_mean_removal: float
    """Truth: 1 - mean remaining ink of the instructed mark."""


class SceneScorer:
    """Renders scoring frames of a connected :class:`hardware.rig.SimulatedRig` and scores ink removal between two.

    The rig must have a ``scene`` camera configured (its pose, not its size, is used: the scorer
    renders at its own ``width`` x ``height``).
    """

    def __init__(self, rig, width: int = 320, height: int = 240, margin_px: int = 3, camera: str = "scene") -> None:
        configured = [c.name for c in rig.config.cameras]
        if camera not in configured:
            raise ValueError(f"camera: the rig has no {camera!r} camera (configured: {sorted(configured)})")
        self.rig = rig
        self.camera = camera
        self.width, self.height = int(width), int(height)
        self.margin = int(margin_px)
        self._regions: dict[str, np.ndarray] = {}
        self.colours = {m.name: np.asarray(m.rgba[:3], float) for m in rig.scene.marks}
        self.thresholds = {m.name: self._calibrate(m.name) for m in rig.scene.marks}

    def _calibrate(self, mark: str, fraction: float = 0.5) -> float:
        """Chroma of the mark's cells rendered at ``fraction`` ink (lighting and gamma make the
        rendered chroma non-linear in the ink); the ink state is restored afterwards."""
        saved = self.rig.ink_cells(mark)
        try:
            self.rig.set_ink_cells(mark, fraction)
            img = self.render()
        finally:
            self.rig.set_ink_cells(mark, saved)
        c, _ = chroma_threshold(self.colours[mark], fraction=fraction)
        ch = _chroma(img.astype(float) / 255.0, c)[self.region(mark, margin=-1)]
        # the interior of the mark: pixels of the cells, not the board around them
        return float(np.median(ch))

    def close(self) -> None:
        """Nothing to release: the rig owns its renderers (kept for callers that close scorers)."""

    def render(self, show_arm: bool = False) -> np.ndarray:
        """Scoring frame (H, W, 3) uint8 of the current board (arms hidden unless ``show_arm``)."""
        return self.rig.render_camera(self.camera, self.height, self.width, show_arms=show_arm)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) [column, row] of base-frame points (N, 3) in the scoring camera."""
        pos, base_R_cam, fovy = self.rig.camera_pose(self.camera)
        pc = (np.asarray(points, float) - pos) @ base_R_cam  # camera looks along -z, y up
        f = 0.5 * self.height / np.tan(0.5 * np.deg2rad(fovy))
        depth = -pc[:, 2]
        if np.any(depth <= 0):
            raise ValueError("points: behind the scoring camera")
        return np.column_stack([0.5 * self.width + f * pc[:, 0] / depth, 0.5 * self.height - f * pc[:, 1] / depth])

    def region(self, mark: str, margin: int | None = None) -> np.ndarray:
        """Bool (H, W): the projected rectangle of ``mark`` dilated by ``margin`` px (default
        ``margin_px``; negative erodes)."""
        margin = self.margin if margin is None else int(margin)
        key = (mark, margin)
        if key not in self._regions:
            import cv2

            u0, v0, u1, v1 = self.rig.scene.mark(mark).rect_uv()
            corners = np.array([[u0, v0, 0.0], [u1, v0, 0.0], [u1, v1, 0.0], [u0, v1, 0.0]])
            px = self.project(self.rig.scene.board_to_base(corners))
            img = np.zeros((self.height, self.width), np.uint8)
            cv2.fillConvexPoly(img, np.rint(px).astype(np.int32), 1)
            if margin != 0:
                k = 2 * abs(margin) + 1
                img = (cv2.dilate if margin > 0 else cv2.erode)(img, np.ones((k, k), np.uint8))
            self._regions[key] = img.astype(bool)
        return self._regions[key]

    def removal(self, start: np.ndarray, end: np.ndarray, mark: str) -> tuple[float, int]:
        """(removal fraction, initially inked pixels) of ``mark`` between scoring frames."""
        return pixel_removal(start, end, self.colours[mark], region=self.region(mark), threshold=self.thresholds[mark])

    def score(self, start: np.ndarray, end: np.ndarray, referent: str) -> InkScore:
        """:class:`InkScore` of ``referent`` (and the other mark) between scoring frames, plus grid truth now."""
        names = [m.name for m in self.rig.scene.marks]
        if referent not in names:
            raise ValueError(f"referent: expected one of {names}, found {referent!r}")
        other = next(n for n in names if n != referent)
        rem, n0 = self.removal(start, end, referent)
        rem_o, _ = self.removal(start, end, other)
        g, gm = grid_removal(self.rig, referent)
        go, _ = grid_removal(self.rig, other)
        return InkScore(referent, rem, rem_o, rem >= SUCCESS_THRESHOLD, n0, g, go, gm)
