"""Ink removal from the scene camera against the simulator's ink grid (real MuJoCo rendering)."""

import numpy as np
import pytest

from hardware.mujoco_fr3.evaluation.scoring import SceneScorer, chroma_threshold, ink_pixel_mask, pixel_removal


@pytest.fixture(scope="module")
def rig():
    from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig
    from hardware.rig import CameraConfig

    r = MujocoRig(MujocoRigConfig(cameras=[CameraConfig("scene", 64, 64), CameraConfig("wrist", 64, 64)]))
    r.connect()
    yield r
    r.disconnect()


def test_chroma_threshold_is_half_ink():
    c, thr = chroma_threshold((0.85, 0.08, 0.06))
    assert c == 0
    # exact: white + 0.5 (ink - white) = (0.91, 0.525, 0.51)
    assert thr == pytest.approx((0.91 - 0.525) / 0.91)
    img = np.zeros((1, 3, 3), np.uint8)
    img[0, 0] = (np.array([0.97, 0.97, 0.96]) * 255).astype(np.uint8)  # board
    img[0, 1] = (np.array([0.85, 0.08, 0.06]) * 255).astype(np.uint8)  # full ink
    img[0, 2] = (0.6 * img[0, 1]).astype(np.uint8)  # full ink in shade
    assert ink_pixel_mask(img, (0.85, 0.08, 0.06)).tolist() == [[False, True, True]]


def test_pixel_score_tracks_ink_grid(rig):
    rig.reset_posture(rig.postures.start, rig.postures.start)
    sc = SceneScorer(rig)
    start = sc.render()
    for name in ("left", "right"):
        assert sc.region(name).sum() > 100
        assert ink_pixel_mask(start, sc.colours[name], region=sc.region(name)).sum() > 0.5 * sc.region(name).sum() * 0.5
    # Wipe the left mark's cells with u below the mark centre (half the mark), and leave the right one.
    cells = rig.ink.cells["left"]
    wiped = cells[:, 0] < np.median(cells[:, 0])
    rng = np.random.default_rng(0)
    rig.set_ink_cells("left", np.where(wiped, rng.uniform(0.0, 0.3, wiped.size), rng.uniform(0.7, 1.0, wiped.size)))
    end = sc.render()
    s = sc.score(start, end, "left")
    assert s.grid_removal == pytest.approx(wiped.mean())
    assert abs(s.removal - s.grid_removal) < 0.08
    assert s.removal_other < 0.02 and s.grid_removal_other == 0.0
    assert s.success == (s.removal >= 0.5)
    # Wiping the wrong mark earns nothing for the instructed one.
    s_right = sc.score(start, end, "right")
    assert s_right.removal < 0.02 and not s_right.success
    # Fully wiped.
    rig.set_ink_cells("left", 0.0)
    assert sc.score(start, sc.render(), "left").removal > 0.97
    rig.set_ink_cells("left", 1.0)
    sc.close()


def test_pixel_removal_needs_ink_in_view():
    blank = np.full((8, 8, 3), 240, np.uint8)
    with pytest.raises(ValueError, match="no ink-coloured pixels"):
        pixel_removal(blank, blank, (0.85, 0.08, 0.06))
