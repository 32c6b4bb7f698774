"""The open-loop stroke diagnostic on chunks whose answer is known."""

import numpy as np
import pytest

from pipelines.open_loop import stroke_metrics

H = 32


def _stroke(n, amp=0.1, period=60, phase=0.0):
    t = np.arange(n)
    axis = np.array([0.6, 0.8, 0.0])
    return np.array([0.4, 0.0, 0.3]) + amp * np.sin(2 * np.pi * t / period + phase)[:, None] * axis


def test_exact_chunks_reproduce_the_demonstrated_strokes():
    demo = _stroke(300)
    chunks = [(s, demo[s:s + H]) for s in range(0, 300, 3)]
    m = stroke_metrics(chunks, demo)
    assert m["frames"] == 300
    assert m["std_newest_m"] == pytest.approx(m["std_demonstrated_m"], rel=1e-12)
    assert m["std_ensembled_m"] == pytest.approx(m["std_demonstrated_m"], rel=1e-12)
    assert m["chunk_span_m"] == pytest.approx(m["demonstrated_span_m"], rel=1e-12)
    assert m["std_demonstrated_m"] == pytest.approx(0.1 / np.sqrt(2), rel=0.01)  # a sine's std
    assert m["tracking_rms_ensembled_m"] == pytest.approx(0.0, abs=1e-12)


def test_chunks_that_disagree_in_phase_keep_their_span_but_ensemble_to_less():
    """Every chunk strokes fully, but half of them half a period out of phase: the ensembled
    trajectory averages opposite strokes, while each chunk's own span is the demonstrated one."""
    demo = _stroke(300)
    flipped = _stroke(300 + H, phase=np.pi)
    chunks = [(s, (demo if (s // 3) % 2 == 0 else flipped)[s:s + H]) for s in range(0, 300 - H, 3)]
    m = stroke_metrics(chunks, demo)
    assert m["chunk_span_m"] == pytest.approx(m["demonstrated_span_m"], rel=0.05)
    assert m["std_ensembled_m"] < 0.3 * m["std_demonstrated_m"]
    assert m["std_newest_m"] > 0.8 * m["std_demonstrated_m"]


def test_small_chunks_show_small_spans():
    demo = _stroke(300)
    centre = demo.mean(0)
    chunks = [(s, centre + 0.25 * (demo[s:s + H] - centre)) for s in range(0, 300, 3)]
    m = stroke_metrics(chunks, demo)
    assert m["chunk_span_m"] == pytest.approx(0.25 * m["demonstrated_span_m"], rel=1e-9)
    assert m["std_ensembled_m"] == pytest.approx(0.25 * m["std_demonstrated_m"], rel=1e-9)


def test_velocity_probe_signs_leads_by_the_demonstrated_direction():
    from pipelines.open_loop import velocity_probe

    axis = np.array([1.0, 0.0, 0.0])
    # Two frames moving in opposite directions: demonstrated lead +2 cm and -2 cm along the axis; the
    # policy predicts 3 cm ahead, 1 cm behind with dq = 0, and 3 cm behind with -dq, each time.
    probes = [(np.array([0.02, 0.01, 0.0]), np.array([0.03, 0, 0]), np.array([-0.01, 0, 0]), np.array([-0.03, 0, 0])),
              (np.array([-0.02, 0.0, 0.05]), np.array([-0.03, 0, 0]), np.array([0.01, 0, 0]), np.array([0.03, 0, 0]))]
    got = velocity_probe(probes, axis)
    assert got["probe_frames"] == 2
    assert got["lead_demonstrated_m"] == pytest.approx(0.02) and got["lead_predicted_m"] == pytest.approx(0.03)
    assert got["lead_dq_zero_m"] == pytest.approx(-0.01) and got["lead_dq_reversed_m"] == pytest.approx(-0.03)
    assert velocity_probe([], axis)["probe_frames"] == 0


def test_stiffness_metrics_take_masked_labels_and_every_prediction():
    from pipelines.open_loop import stiffness_by_manner, stiffness_metrics

    lab = np.log(np.tile([100.0, 50, 600, 20, 20, 20], (4, 1)))
    lab[0, 0] = np.log(400.0)  # masked out below: must not count
    pred = np.log(np.tile([200.0, 60, 500, 20, 20, 20], (4, 1)))
    pred[0, 0] = np.log(50.0)
    mask = np.ones((4, 6), bool)
    mask[0, 0] = False
    mask[:, 1] = False
    got = stiffness_metrics(pred, lab, mask)
    assert got["k_x_label"] == pytest.approx(100.0) and got["k_x_pred_masked"] == pytest.approx(200.0)
    assert got["k_x_pred_all"] == pytest.approx(np.exp(np.mean(np.log([50.0, 200, 200, 200]))))
    assert np.isnan(got["k_y_label"]) and np.isnan(got["k_y_pred_masked"]) and got["k_y_pred_all"] == pytest.approx(60.0)
    assert got["k_z_label"] == pytest.approx(600.0)

    import pandas as pd

    df = pd.DataFrame({"manner": ["firmly", "firmly", "normally", "normally"],
                       "k_x_label": [200.0, 180, 120, 130], "k_x_pred_masked": [150.0, 150, 150, 150],
                       "k_x_pred_all": [100.0, 110, 90, 95]})
    t = stiffness_by_manner(df).set_index("figure")
    assert t.loc["label", "firmly"] == pytest.approx(np.sqrt(200 * 180)) and t.loc["label", "d"] > 0.8
    assert np.isnan(t.loc["pred_masked", "d"])  # no spread: d undefined
    assert t.loc["pred_all", "n_normally"] == 2
