"""Evaluation tables on synthetic results against hand-computed statistics."""

import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from compliance.evaluation.tables import (
    demonstrated_kx, results_frame, table_chain, table_e1, table_frozen, table_manner_force, to_markdown,
)


def _rows():
    rows = []
    force = {"firmly": [9.0, 10.0, 12.0], "normally": [6.0, 7.0, 6.5]}
    kx = {"firmly": [150.0, 140.0, 160.0], "normally": [120.0, 110.0, 130.0]}
    for m in ("firmly", "normally"):
        for i in range(3):
            rows.append({"policy": "ours", "seed": i, "referent": "left", "manner": m, "frozen": False,
                         "success": i < 2, "removal": 0.3 * i, "peak_est": 20.0 + i, "rms_est": force[m][i],
                         "stopped": i == 2 and m == "firmly", "cmd_k_x": kx[m][i]})
    rows.append({"policy": "ours", "seed": 9, "referent": "left", "manner": "firmly", "frozen": True,
                 "success": False, "removal": 0.1, "peak_est": 5.0, "rms_est": 3.0, "stopped": False, "cmd_k_x": 100.0})
    return rows, force, kx


def _d(a, b):
    a, b = np.asarray(a), np.asarray(b)
    sp = np.sqrt(((len(a) - 1) * a.var(ddof=1) + (len(b) - 1) * b.var(ddof=1)) / (len(a) + len(b) - 2))
    return (a.mean() - b.mean()) / sp


def test_e1_by_hand():
    rows, *_ = _rows()
    t = table_e1(rows).iloc[0]
    assert t["n"] == 6 and t["stops"] == 1
    assert t["success_rate"] == pytest.approx(4 / 6)
    assert t["removal_mean_pct"] == pytest.approx(100 * np.mean([0, 0.3, 0.6] * 2))
    assert t["rms_sd_N"] == pytest.approx(np.std([9, 10, 12, 6, 7, 6.5], ddof=1))
    assert "ours" in to_markdown(table_e1(rows))


def test_chain_and_manner_force_by_hand():
    rows, force, kx = _rows()
    demo = demonstrated_kx([
        {"manner": "firmly", "log_k": np.log([[140.0] * 6, [160.0] * 6, [999.0] * 6]), "mask": np.array([[1] * 6, [1] * 6, [0] * 6], bool)},
        {"manner": "firmly", "log_k": np.log([[150.0] * 6]), "mask": np.ones((1, 6), bool)},
        {"manner": "normally", "log_k": np.log([[100.0] * 6]), "mask": np.ones((1, 6), bool)},
        {"manner": "normally", "log_k": np.log([[120.0] * 6]), "mask": np.ones((1, 6), bool)},
        {"manner": "normally", "log_k": np.log([[50.0] * 6]), "mask": np.zeros((1, 6), bool)},
    ])
    assert demo["firmly"] == pytest.approx([np.sqrt(140 * 160), 150.0])
    assert demo["normally"] == pytest.approx([100.0, 120.0])
    t = table_chain(rows, demo)
    d0 = t.iloc[0]
    assert d0["firmly"] == pytest.approx(np.exp(np.mean(np.log(demo["firmly"]))))
    assert d0["d"] == pytest.approx(_d(np.log(demo["firmly"]), np.log(demo["normally"])))
    ck = t[t["link"] == "commanded K_x"].iloc[0]
    assert ck["firmly"] == pytest.approx(np.exp(np.mean(np.log(kx["firmly"]))))
    assert ck["d"] == pytest.approx(_d(np.log(kx["firmly"]), np.log(kx["normally"])))
    rf = t[t["link"] == "realized force"].iloc[0]
    assert rf["firmly"] == pytest.approx(np.mean(force["firmly"]))
    assert rf["d"] == pytest.approx(_d(force["firmly"], force["normally"]))
    assert rf["p"] == pytest.approx(mannwhitneyu(force["firmly"], force["normally"], alternative="two-sided").pvalue)
    mf = table_manner_force(rows).iloc[0]
    assert mf["n_firmly"] == 3 and mf["d"] == pytest.approx(rf["d"])


def test_frozen_by_hand():
    rows, *_ = _rows()
    t = table_frozen(rows).iloc[0]
    assert (t["live_k"], t["live_n"], t["frozen_k"], t["frozen_n"]) == (4, 6, 0, 1)
    assert t["delta_pts"] == pytest.approx(-100 * 4 / 6)


def test_missing_field_is_named():
    with pytest.raises(ValueError, match="rms_est"):
        results_frame([{"policy": "x", "seed": 0, "referent": "left", "manner": "firmly", "frozen": False,
                        "success": True, "removal": 1.0, "peak_est": 1.0, "stopped": False}])


def _decode(png: bytes) -> np.ndarray:
    import io

    from PIL import Image

    assert png[:4] == b"\x89PNG"
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def _pixels_near(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> int:
    return int((np.abs(img - np.asarray(rgb)).max(axis=-1) <= tol).sum())


def test_profiles():
    from compliance.evaluation import PROFILES, evaluation_cells

    cells = list(evaluation_cells(PROFILES["demo"], ["fixed_k", "ours"], [0]))
    assert len(cells) == 4 * (1 + 2)  # ours also frozen
    assert len({c["seed"] for c in cells}) == 4
    full = list(evaluation_cells(PROFILES["full"], ["ours"], [0, 1, 2], frozen_policies=()))
    assert len(full) == 2 * 4 * 3  # 8 per seed over the 2x2 grid, 24 per policy


def test_force_traces_draw_each_manner_in_its_colour():
    from compliance.evaluation.figures import force_traces_by_manner

    t = np.linspace(0, 1, 10)
    both = _decode(force_traces_by_manner({"firmly": [(t, t)], "normally": [(t, 0.5 * t)]}))
    firm_only = _decode(force_traces_by_manner({"firmly": [(t, t)]}))
    # The manner colours drawn at alpha 0.7 over the white axes.
    red, blue = (tuple(round(0.7 * c + 0.3 * 255) for c in rgb) for rgb in ((0xC0, 0x39, 0x2B), (0x3A, 0x6F, 0xB0)))
    assert _pixels_near(both, red) > 100 and _pixels_near(both, blue) > 100
    assert _pixels_near(firm_only, red) > 100 and _pixels_near(firm_only, blue) == 0


def test_video_strip_places_frames_on_a_grid():
    from compliance.evaluation.figures import video_strip

    # Row 0 red, row 1 green; column 2 of row 1 blue: each must show up in its own grid cell.
    frames = np.zeros((2, 3, 8, 8, 3), np.uint8)
    frames[0, ..., 0] = 255
    frames[1, ..., 1] = 255
    frames[1, 2] = (0, 0, 255)
    img = _decode(video_strip(frames, [0, 1, 2], rows=["a", "b"]))
    h, w = img.shape[:2]
    assert w > h  # three columns, two rows
    red = np.abs(img - (255, 0, 0)).max(-1) < 30
    green = np.abs(img - (0, 255, 0)).max(-1) < 30
    blue = np.abs(img - (0, 0, 255)).max(-1) < 30
    ry, _ = np.nonzero(red)
    gy, gx = np.nonzero(green)
    by, bx = np.nonzero(blue)
    assert red.sum() > 500 and green.sum() > 500 and blue.sum() > 200
    assert ry.max() < gy.min()  # the red row above the green one
    assert by.min() > ry.max() and bx.min() > gx.max()  # blue: second row, right of the green cells
    with pytest.raises(ValueError, match="frames: expected"):
        video_strip(np.zeros((8, 8, 3), np.uint8))
