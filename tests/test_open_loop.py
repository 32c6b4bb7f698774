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
