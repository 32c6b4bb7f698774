"""Evaluation tables on synthetic results against hand-computed statistics."""

import argparse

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
                         "success": i < 2, "removal": 0.3 * i, "peak_est": 45.0 if (i, m) == (1, "normally") else 20.0 + i,
                         "rms_est": force[m][i],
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
    assert t["n"] == 6 and t["stops"] == 1 and t["live_stops"] == 1  # post hoc (peak > 40 N) and live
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
    assert "applied K_x at the board" not in set(t["link"])
    # with the at-board K_x of the pose diagnostics: its own link, same statistics
    board = {"firmly": [200.0, 220.0, 180.0], "normally": [120.0, 130.0, 110.0]}
    seen = {"firmly": 0, "normally": 0}
    with_board = []
    for r in rows:
        r = dict(r)
        if not r["frozen"]:
            r["board_k_x"] = board[r["manner"]][seen[r["manner"]]]
            seen[r["manner"]] += 1
        with_board.append(r)
    bk = table_chain(with_board, demo).query("link == 'applied K_x at the board'").iloc[0]
    assert bk["firmly"] == pytest.approx(np.exp(np.mean(np.log(board["firmly"]))))
    assert bk["d"] == pytest.approx(_d(np.log(board["firmly"]), np.log(board["normally"])))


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
    assert len(list(evaluation_cells(PROFILES["repro"], ["hybrid", "ours"], [0]))) == 4 * 4 * (1 + 2)
    full = list(evaluation_cells(PROFILES["full"], ["ours"], [0, 1, 2], frozen_policies=()))
    assert len(full) == 2 * 4 * 3  # 8 per seed over the 2x2 grid, 24 per policy
    assert len(list(evaluation_cells(PROFILES["full"], ["force_in", "hybrid"], [0]))) == 2 * 4 * 2 * 2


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


def test_truth_table_and_summary_by_hand():
    from compliance.evaluation.report import dumps, summary
    from compliance.evaluation.tables import table_truth

    rows, force, kx = _rows()
    for i, r in enumerate(rows):
        r.update(grid_removal=0.5, grid_removal_other=0.1 * (i % 2), grid_mean_removal=0.6, rms_true=8.0 + i,
                 contact_frac_true=0.5, contact_frac_est=0.5 + 0.05 * i, other_contact_frac=0.0,
                 false_contact_free=0.01 * i, false_contact_settled=0.002 * i,
                 joint_limit_frac=0.25 if i == 0 else 0.0, policy_log_k=True)
    t = table_truth(rows).iloc[0]
    live = [r for r in rows if not r["frozen"]]
    assert t["n"] == 6 and t["grid_removal_pct"] == pytest.approx(50.0)
    assert t["grid_mean_removal_pct"] == pytest.approx(60.0)
    assert t["wrong_mark_pct"] == pytest.approx(100 * np.mean([r["grid_removal_other"] for r in live]))
    assert t["rms_true_N"] == pytest.approx(np.mean([r["rms_true"] for r in live]))
    assert t["contact_gap_max"] == pytest.approx(0.25)
    assert t["false_contact_free"] == pytest.approx(np.mean([r["false_contact_free"] for r in live]))
    assert t["false_contact_settled"] == pytest.approx(np.mean([r["false_contact_settled"] for r in live]))
    assert t["joint_limit"] == pytest.approx(0.25 / 6)
    s = summary(rows, {"firmly": [150.0, 160.0], "normally": [100.0, 110.0]}, ["ours"], plan="test")
    o = s["policies"]["ours"]
    assert o["n"] == 6 and o["stops"] == 1 and o["success"] == pytest.approx(4 / 6)
    assert o["grid_removal"] == pytest.approx(0.6) and o["grid_cells_clean"] == pytest.approx(0.5)
    assert o["realized_force"]["firmly"] == pytest.approx(np.mean(force["firmly"]))
    assert o["realized_force"]["d"] == pytest.approx(_d(force["firmly"], force["normally"]))
    assert o["commanded_kx"]["firmly"] == pytest.approx(np.exp(np.mean(np.log(kx["firmly"]))))
    assert o["frozen_force"]["n"] == 1
    assert s["demonstrated_kx"]["d"] == pytest.approx(_d(np.log([150, 160]), np.log([100, 110])))
    assert '"commit": null' in dumps(s)  # NaN and None read as null
    assert s["replan_every"] is None  # rows that do not say
    assert summary([{**r, "replan_every": 32} for r in rows], None, ["ours"], plan="t")["replan_every"] == 32
    assert summary([{**r, "replan_every": 3 + 29 * (i % 2)} for i, r in enumerate(rows)], None, ["ours"],
                   plan="t")["replan_every"] == [3, 32]


def test_evaluation_replanning_option_reaches_the_rollouts_and_is_checked(monkeypatch):
    import dagster as dg

    from assets.evaluation import EvaluationConfig, _env_replan_every, _profile, _rollout_config
    from pipelines.cli import _replan_every_arg

    prof = _profile(EvaluationConfig(profile="repro"))
    assert _rollout_config(prof, EvaluationConfig(profile="repro")).replan_every == 3  # the paper's
    cfg = _rollout_config(prof, EvaluationConfig(profile="repro", replan_every=32))
    assert cfg.replan_every == 32 and cfg.bias_hold_s == prof.bias_hold_s
    assert cfg.image_size == (prof.camera_size, prof.camera_size)
    for bad in (0, 33):
        with pytest.raises(dg.Failure, match=f"replan_every.*expected an integer in \\[1, 32\\].*found {bad}"):
            _profile(EvaluationConfig(profile="repro", replan_every=bad))
    monkeypatch.setenv("FREE_COMPLIANCE_REPLAN_EVERY", "16")
    assert _env_replan_every() == 16
    monkeypatch.setenv("FREE_COMPLIANCE_REPLAN_EVERY", "often")
    with pytest.raises(ValueError, match="FREE_COMPLIANCE_REPLAN_EVERY: expected an integer.*'often'"):
        _env_replan_every()
    assert _replan_every_arg("32") == 32
    for bad in ("0", "33", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match=f"expected an integer in \\[1, 32\\].*'{bad}'"):
            _replan_every_arg(bad)


def test_rollout_length_covers_the_demonstrations():
    from compliance.evaluation.profiles import PROFILES, cell_durations

    demos = [{"referent": r, "manner": m, "wiping_end_s": 10.0 + i}
             for i, (r, m) in enumerate([("left", "firmly"), ("left", "normally"), ("right", "firmly"),
                                         ("right", "normally")])]
    demos.append({"referent": "left", "manner": "firmly", "wiping_end_s": 20.0})
    d = cell_durations(demos, PROFILES["demo"])
    assert d[("left", "firmly")] == pytest.approx(20.0 + PROFILES["demo"].margin_s)
    assert d[("right", "normally")] == pytest.approx(13.0 + PROFILES["demo"].margin_s)
    assert cell_durations(demos, PROFILES["full"])[("left", "normally")] == pytest.approx(43.5)  # the paper's floor
    with pytest.raises(ValueError, match="right/normally"):
        cell_durations(demos[:3], PROFILES["demo"])


def test_replay_policy_follows_the_demonstration_in_time():
    from types import SimpleNamespace

    from compliance.session import Phase
    from hardware.mujoco_fr3.evaluation.reference import replay_policy

    n = 3000
    t = np.arange(n) * 1e-3
    phase = np.where(t < 1.0, int(Phase.HOLD), int(Phase.MOVING)).astype(float)[:, None]
    pose = np.zeros((n, 7))
    pose[:, 0] = t  # x = time, identity orientation
    pose[:, 6] = 1.0
    channels = {"leader.pose": pose, "phase": phase}

    class Rec:
        def __init__(self):
            self.t, self.spec = t, SimpleNamespace(session_id="demo")

        def __getitem__(self, k):
            return channels[k]

    idx = np.arange(0, n, 100)
    labels = SimpleNamespace(frame_index=idx, log_k=np.log(np.full((idx.size, 6), 500.0)),
                             mask=np.tile([True, False, True, True, True, True], (idx.size, 1)))
    pol = replay_policy(Rec(), labels, fallback_log_k=np.log(np.full(6, 77.0)), horizon=4)
    out = pol({"t": 0.5})
    np.testing.assert_allclose(out["x_eq"][:, 0], 1.0 + 0.5 + np.arange(4) / 30.0, atol=1.5e-3)
    np.testing.assert_allclose(np.exp(out["log_k"][:, 1]), 77.0)  # masked: the Fitted-K fallback
    np.testing.assert_allclose(np.exp(out["log_k"][:, 0]), 500.0)
    late = pol({"t": 10.0})
    np.testing.assert_allclose(late["x_eq"][:, 0], t[-1])  # held at the end
    assert "log_k" not in replay_policy(Rec(), None, fallback_log_k=np.zeros(6))({"t": 0.0})


def test_cells_and_training_tables_by_hand():
    from compliance.evaluation.figures import validation_loss_curves
    from compliance.evaluation.tables import table_cells, table_training

    rows, force, kx = _rows()
    rows = [{**r, "rms_true": r["rms_est"] - 1.0, "grid_mean_removal": 0.5, "grid_removal_other": 0.0} for r in rows]
    t = table_cells(rows, {("left", "firmly"): [200.0, 50.0]})
    assert list(zip(t["referent"], t["manner"])) == [("left", "firmly"), ("left", "normally")]  # frozen left out
    firm = t.iloc[0]
    assert firm["n"] == 3 and firm["success_pct"] == pytest.approx(100 * 2 / 3)
    assert firm["cmd_k_x"] == pytest.approx(np.exp(np.mean(np.log(kx["firmly"]))))
    assert firm["demo_k_x"] == pytest.approx(100.0)  # geometric mean of 200 and 50
    assert np.isnan(t.iloc[1]["demo_k_x"]) and firm["rms_true_n"] == pytest.approx(np.mean(force["firmly"]) - 1)

    tr = table_training([{"policy": "ours", "seed": 0, "steps": 1000, "val_losses": [[0, 2.0], [500, 1.0], [1000, 1.2]],
                          "selected_step": 500, "stopped_early": True},
                         {"policy": "hybrid", "seed": 0, "steps": 1000, "val_losses": [[0, 2.0], [1000, 0.9]]},
                         {"policy": "fixed_k", "seed": 0, "steps": 10, "val_losses": []}])
    assert tr.iloc[0][["val_first", "val_best", "best_step", "val_last"]].tolist() == [2.0, 1.0, 500, 1.2]
    assert not tr.iloc[0]["still_falling"] and tr.iloc[1]["still_falling"] and np.isnan(tr.iloc[2]["val_best"])
    assert tr.iloc[0]["selected_step"] == 500 and tr.iloc[0]["stopped_early"] and np.isnan(tr.iloc[1]["selected_step"])
    assert validation_loss_curves({"ours": [[0, 2.0], [500, 1.0]]})[:4] == b"\x89PNG"


def test_closed_loop_pose_on_synthetic_geometry():
    """A TCP that descends 5 cm onto a tilted plane, strokes +-10 cm along the plane's x axis with its
    equilibrium 8 mm beyond the surface, and returns: every figure known exactly."""
    from compliance.evaluation.diagnostics import closed_loop_pose
    from compliance.evaluation.tables import table_pose

    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q.T  # rows: contact axes in base coordinates
    origin = np.array([0.5, 0.0, 0.4])
    t = np.arange(0, 10, 0.001)
    policy = t >= 1.0
    n_off = np.interp(t, [0, 1, 2, 8, 9, 10], [0.05, 0.05, 0.0, 0.0, 0.05, 0.05])
    u = np.where((t > 2) & (t < 8), 0.1 * np.sin(2 * np.pi * (t - 2) / 2), 0.0)
    tcp = origin + np.outer(u, R[0]) + np.outer(n_off, -R[2])  # the off-board side is -normal
    x_eq = tcp + np.outer(np.where(n_off < 0.01, 0.008, 0.0), R[2])  # 8 mm beyond (into the board)
    d = closed_loop_pose(t, policy, tcp, x_eq, R, origin)
    at_board = (n_off < 0.01) & policy
    assert d["near_board_frac"] == pytest.approx(at_board.sum() / policy.sum(), abs=2 / policy.sum())  # a boundary sample
    assert d["min_distance_cm"] == pytest.approx(0.0, abs=1e-9)
    assert d["x_eq_depth_mm"] == pytest.approx(8.0, abs=1e-9)
    span = np.percentile(u[at_board], 95) - np.percentile(u[at_board], 5)
    assert d["stroke_span_cm"] == pytest.approx(100 * span, rel=1e-9)
    assert d["end_from_start_cm"] == pytest.approx(0.0, abs=1e-9)
    assert d["trace_t"][0] == 0.0 and d["trace_distance_cm"][0] == pytest.approx(5.0)
    # the at-board path, every 50 ms: the stroke along the plane's x axis, nothing off the board
    from compliance.evaluation.diagnostics import board_plane_path

    on = n_off[policy][::50] < 0.0099  # no sample within float noise of the 1 cm threshold
    expected = 100 * np.c_[u[policy][::50], 0 * u[policy][::50]][on]
    assert abs(len(d["trace_plane_cm"]) - on.sum()) <= 1 and 0 < on.sum() < policy.sum() / 50
    np.testing.assert_allclose(board_plane_path(t[policy], tcp[policy], R, origin, near_m=0.0099), expected,
                               atol=1e-9)
    assert d["inplane_lead_cm"] == pytest.approx(0.0, abs=1e-9)  # the equilibrium is straight beyond the TCP
    # in-plane speed: the stroke's displacement over the 50 ms window centred on each at-board sample,
    # from the closed form of u(t)
    def u_at(tt):
        return np.where((tt > 2) & (tt < 8), 0.1 * np.sin(2 * np.pi * (tt - 2) / 2), 0.0)

    speed = np.abs(u_at(t + 0.025) - u_at(t - 0.025)) / 0.05
    assert d["inplane_speed_cm_s"] == pytest.approx(100 * np.median(speed[at_board]), rel=1e-3)
    assert d["stalled_frac"] == pytest.approx(np.mean(speed[at_board] < 0.01), abs=2e-3)
    stuck = closed_loop_pose(t, policy, np.tile(origin - 0.05 * R[2], (t.size, 1)), x_eq, R, origin)
    assert stuck["near_board_frac"] == 0.0 and np.isnan(stuck["x_eq_depth_mm"]) and np.isnan(stuck["stroke_span_cm"])
    assert np.isnan(stuck["inplane_lead_cm"]) and np.isnan(stuck["stalled_frac"])
    # pressing in place with the equilibrium 3 cm ahead along the plane's y axis: all stalled, lead 3 cm
    pinned = origin + np.zeros((t.size, 3))
    pressed = closed_loop_pose(t, policy, pinned, pinned + 0.03 * R[1] + 0.008 * R[2], R, origin)
    assert pressed["inplane_lead_cm"] == pytest.approx(3.0) and pressed["stalled_frac"] == 1.0
    assert pressed["inplane_speed_cm_s"] == 0.0
    # applied K_x: 400 N/m at the board, 100 N/m off it; the board figure takes the at-board samples only
    k_app = np.tile([100.0, 80, 600, 20, 20, 20], (t.size, 1))
    k_app[n_off < 0.01, 0] = 400.0
    k_app[~policy, 0] = 1.0  # the hold phase is left out
    with_k = closed_loop_pose(t, policy, tcp, x_eq, R, origin, k_applied=k_app)
    assert with_k["board_k_x"] == pytest.approx(400.0, rel=1e-12)
    assert "board_k_x" not in d
    assert np.isnan(closed_loop_pose(t, policy, np.tile(origin - 0.05 * R[2], (t.size, 1)), x_eq, R, origin,
                                     k_applied=k_app)["board_k_x"])

    rows, *_ = _rows()
    rows = [{**r, **({k: v for k, v in d.items() if not k.startswith("trace")} if r["manner"] == "firmly" else
                     {k: v for k, v in stuck.items() if not k.startswith("trace")})} for r in rows]
    tp = table_pose(rows).iloc[0]
    assert tp["n"] == 6 and tp["x_eq_depth_mm"] == pytest.approx(8.0)  # NaN rollouts left out of the mean
    assert tp["near_board_frac"] == pytest.approx(d["near_board_frac"] / 2)


def test_board_paths_figure_and_demonstration_paths():
    from compliance.evaluation.diagnostics import board_plane_path
    from compliance.evaluation.figures import board_paths

    R, origin = np.eye(3), np.zeros(3)
    t = np.arange(0, 2, 0.001)
    tcp = np.c_[np.sin(t), np.zeros_like(t), np.where(t < 1, 0.05, 0.0)]  # off the board for 1 s, then on it
    p = board_plane_path(t, tcp, R, origin)
    np.testing.assert_allclose(p, 100 * np.c_[np.sin(t[1000::50]), 0 * t[1000::50]])
    with pytest.raises(ValueError, match="board_plane_path"):
        board_plane_path(t, tcp[:, :2], R, origin)
    png = board_paths({"ours": {"left-firmly": [p], "right-normally": [p[:3]]}, "replay": {"left-firmly": [p]}},
                      {"left-firmly": [p, p + 1.0]})
    assert png[:4] == b"\x89PNG"


def test_board_distance_figure():
    from compliance.evaluation.figures import board_distance_traces

    t = np.linspace(0, 5, 50)
    png = board_distance_traces({"ours": [(t, 5 - t, "firmly"), (t, 5 - 0.5 * t, "normally")], "replay": [(t, t, "firmly")]})
    assert png[:4] == b"\x89PNG"
