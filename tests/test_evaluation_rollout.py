"""Closed-loop rollouts on the simulated follower (real MuJoCo): wiping, frozen force, protective stop."""

import os

import numpy as np
import pytest

from hardware.mujoco_fr3.evaluation.rollout import RolloutConfig, run_rollout, scripted_press_policy


@pytest.fixture(scope="module")
def rig():
    from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig
    from hardware.rig import CameraConfig

    r = MujocoRig(MujocoRigConfig(cameras=[CameraConfig("scene", 32, 32), CameraConfig("wrist", 32, 32)]))
    r.connect()
    yield r
    r.disconnect()


CFG = RolloutConfig(bias_hold_s=0.3, strip_fractions=(0.0, 1.0), score_size=(120, 160))


def _estimator(rig):
    """The dynamic estimator with the simulator's true eraser (identification is tested elsewhere)."""
    from compliance.identification import DynamicsConfig, PayloadEstimate, WrenchEstimator
    from compliance.robot_model import Fr3Model

    er = rig.scene.eraser
    com = np.asarray(er.com_flange, float)
    pay = PayloadEstimate(mass=er.mass, com=com, theta=np.concatenate([[er.mass], er.mass * com]),
                          residuals=np.zeros((1, 7)), rms_residual=0.0, condition_number=1.0,
                          scaled_condition_number=1.0, singular_values=np.ones(4), n_poses=15)
    return WrenchEstimator(Fr3Model(rig.tcp_offset), pay, dynamics=DynamicsConfig())


@pytest.mark.slow
def test_pressing_on_instructed_mark_removes_its_ink_only(rig):
    pol = scripted_press_policy(rig, "left", depth=0.01, k=[300, 300, 600, 20, 20, 20])
    r = run_rollout(rig, pol, referent="left", manner="firmly", duration_s=8.0, seed=1, config=CFG,
                    estimator=_estimator(rig))
    m = r.metrics
    assert not m["stopped"]
    assert m["grid_removal"] > 0.2 and m["grid_removal_other"] == 0.0
    assert m["removal"] > 0.2 and m["removal_other"] < 0.02
    assert abs(m["removal"] - m["grid_removal"]) < 0.15  # pixel score vs ink-grid truth
    assert abs(m["contact_frac_est"] - m["contact_frac_true"]) < 0.1  # the estimate sees the true contact
    assert m["other_contact_frac"] == 0.0 and m["joint_limit_frac"] == 0.0
    assert 2.0 < m["rms_true"] < 20.0 and 2.0 < m["rms_est"] < 20.0
    assert m["cmd_k_z"] == pytest.approx(600.0)
    # Wiping the left mark scores nothing for an instruction about the right one.
    assert r.ink.removal_other < 0.02
    assert r.frames["strip"].shape[0] == 2


def test_frozen_force_history_holds_first_value(rig):
    seen = []

    def pol(obs):
        seen.append(obs["force_history"].copy())
        x = np.asarray(obs["state"][14:20], float)
        return {"x_eq": np.tile(x, (8, 1))}

    run_rollout(rig, pol, referent="right", manner="normally", duration_s=0.5, seed=0, config=CFG, frozen_force=True)
    assert len(seen) >= 4
    for h in seen[1:]:
        np.testing.assert_array_equal(h, seen[0])
    seen.clear()
    run_rollout(rig, pol, referent="right", manner="normally", duration_s=0.5, seed=0, config=CFG, frozen_force=False)
    assert any(not np.array_equal(h, seen[0]) for h in seen[1:])
    assert seen[0].shape == (20, 6)


def test_protective_stop_on_deep_target(rig):
    from dataclasses import replace

    pol = scripted_press_policy(rig, "right", depth=0.08, k=[1500, 1500, 1500, 20, 20, 20], approach_s=1.0)
    r = run_rollout(rig, pol, referent="right", manner="firmly", duration_s=4.0, seed=2, config=CFG)
    assert r.metrics["stop_posthoc"] and not r.metrics["stopped"]  # the paper's rule: counted, not enforced
    # the trace rows hold the period means of the 1 kHz estimate, as they hold the truth's
    tr = r.traces
    m = min(len(tr["t"]), tr["f_est_1khz"].shape[0] // 10)
    means = tr["f_est_1khz"][: m * 10, :3].reshape(m, 10, 3).mean(1)
    late = tr["t"][:m] >= 0.5
    assert late.sum() > 100
    np.testing.assert_allclose(tr["f_est_norm"][:m][late], np.linalg.norm(means, axis=1)[late], rtol=1e-9, atol=1e-9)
    assert r.metrics["duration_s"] == pytest.approx(4.0, abs=2e-3)
    pol = scripted_press_policy(rig, "right", depth=0.08, k=[1500, 1500, 1500, 20, 20, 20], approach_s=1.0)
    r = run_rollout(rig, pol, referent="right", manner="firmly", duration_s=4.0, seed=2,
                    config=replace(CFG, live_stop=True))
    m = r.metrics
    assert m["stopped"] and m["stop_posthoc"] and r.stop_reason and "40" in r.stop_reason
    assert m["t_stop"] < 4.0 and m["duration_s"] == pytest.approx(m["t_stop"] + CFG.stop_hold_s, abs=2e-3)
    # ended safely: the estimated force at the end is far below the limit
    assert r.traces["f_est_norm"][-1] < 40.0
    assert m["peak_est"] > 40.0


def test_rollout_force_history_equals_the_training_episodes(rig):
    """One recorded demonstration through both paths: the dataset's force token (offline estimate,
    session bias from the hold) and the rollout's (online estimate, bias set at the end of the hold)."""
    from compliance.identification import initial_hold_mask
    from compliance.learning.from_session import force_history_indices
    from compliance.session import SessionSpec
    from hardware.fake import MemorySink
    from hardware.mujoco_fr3.evaluation.rollout import ObservationBuilder, RolloutForceEstimate, _Timeline

    sink = MemorySink()
    rig.record_session(SessionSpec("demo-token", "demonstration", seed=5, operator="op0", referent="left",
                                   manner="firmly", duration_s=12.0, cameras=False), sink)
    rec = sink.to_recording()
    q, dq, tau = rec["follower.q"], rec["follower.dq"], rec["follower.tau_J"]
    est = _estimator(rig)
    hold = initial_hold_mask(rec["phase"], rec.t)
    n_hold = int(hold.sum())
    assert hold[:n_hold].all()  # the demonstration's hold is its first second
    bias = est.estimate(q[hold], dq[hold], tau[hold]).final.mean(0)  # the session_wrench_bias asset
    offline = est.estimate(q, dq, tau, bias=bias).final  # the estimated_wrench asset
    n = q.shape[0]
    f_est = np.zeros((n, 6))
    force = RolloutForceEstimate(est, n_hold, f_est)
    obs = ObservationBuilder(None, f_est, _Timeline(1e-3, n_hold, n - n_hold, 0), task="")
    frames = [n_hold, n_hold + 100, n_hold + 2500, n - 1]  # the first query sees only the hold
    tokens = {}
    for k in range(n):
        force.update(k, q[k], dq[k], tau[k])
        if k in frames:
            tokens[k] = obs.force_history(k)
    for k in frames:
        want = offline[force_history_indices(np.array([k]), 1000.0)[0]]
        np.testing.assert_allclose(tokens[k], want, atol=1e-9)
    assert np.linalg.norm(tokens[n_hold][:, :3], axis=1).max() < 1.0  # bias-corrected: the resting wrench reads ~0


def test_try_rollout_reports_the_pose_of_a_stroking_policy(rig, tmp_path):
    """`pipelines.cli rollout`'s core on the scripted wiper: it presses 10 mm beyond the board and
    strokes +-5 cm along it, so the pose figures must say "at the board, stroking", not "stalled"."""
    from types import SimpleNamespace

    from hardware.mujoco_fr3.evaluation.rollout import board_contact_frame
    from hardware.recording import read_session
    from pipelines.try_rollout import rollout_with_pose

    frame = SimpleNamespace(contact_R_base=board_contact_frame(rig.scene),
                            origin=rig.scene.board_to_base(np.zeros(3)))
    pol = scripted_press_policy(rig, "left", depth=0.01, k=[300, 300, 600, 20, 20, 20], approach_s=1.5)
    path = tmp_path / "r.mcap"
    fig = rollout_with_pose(rig, pol, referent="left", manner="firmly", seed=1, duration_s=5.0, config=CFG,
                            estimator=_estimator(rig), contact_frame=frame, mcap_path=path)
    assert read_session(path).complete
    assert fig["near_board_frac"] > 0.5
    assert fig["x_eq_depth_mm"] == pytest.approx(10.0, abs=3.0)
    assert 5.0 < fig["stroke_span_cm"] < 11.0  # +-5 cm commanded, less the friction lag
    assert fig["inplane_speed_cm_s"] > 3.0 and fig["stalled_frac"] < 0.3
    assert 0.0 <= fig["removal"] <= 1.0 and "contact_frac_true" in fig


def test_try_rollout_names_what_is_not_materialized(tmp_path, monkeypatch):
    from pipelines.try_rollout import run_checkpoint_rollout

    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path))
    monkeypatch.setenv("FREE_COMPLIANCE_DATA", str(tmp_path / "data"))
    with pytest.raises(RuntimeError, match="evaluation_protocol: not materialized in this Dagster instance"):
        run_checkpoint_rollout(tmp_path / "no-checkpoint")


def test_rollout_command_finds_the_default_instance_without_dagster_home(tmp_path, monkeypatch):
    from pipelines.cli import main

    monkeypatch.setenv("DAGSTER_HOME", "restored-after-the-test")  # so the variable the CLI sets is undone
    monkeypatch.delenv("DAGSTER_HOME")
    monkeypatch.setenv("FREE_COMPLIANCE_DATA", str(tmp_path / "data"))
    with pytest.raises(RuntimeError, match="evaluation_protocol: not materialized in this Dagster instance"):
        main(["rollout", "--checkpoint", str(tmp_path / "no-checkpoint")])
    assert os.environ["DAGSTER_HOME"] == str(tmp_path / "data" / "dagster_home")


def test_predictor_policy_passes_the_executed_x_eq_history():
    from types import SimpleNamespace

    from hardware.mujoco_fr3.evaluation.rollout import predictor_policy

    seen = []

    class Fake:
        config = SimpleNamespace(chunk_size=4, max_action_dim=12)
        history_offsets = (1, 4)

        def predict(self, images, state, force, task, noise=None, x_eq_history=None):
            seen.append(x_eq_history)
            return {"x_eq": np.zeros((4, 6))}

    fn = predictor_policy(Fake(), seed=0)
    steps = [np.full(3, -1.0)]  # the start pose, then one executed x_eq per action step
    obs = {"images": {}, "state": None, "force_history": None, "task": "", "x_eq_steps": steps}
    fn(obs)
    steps += [np.full(3, float(i)) for i in range(6)]
    fn(obs)
    assert np.array_equal(seen[0], np.full((2, 3), -1.0))  # before any step: the start pose
    assert np.array_equal(seen[1], np.array([[5.0] * 3, [2.0] * 3]))  # steps 5 (1 back) and 2 (4 back)


@pytest.mark.parametrize("fixed", [False, True])
def test_predictor_policy_noise_is_seeded_and_fixed_on_request(fixed):
    from types import SimpleNamespace

    from hardware.mujoco_fr3.evaluation.rollout import predictor_policy

    class Fake:
        config = SimpleNamespace(chunk_size=4, max_action_dim=12)
        history_offsets = ()

        def __init__(self):
            self.noises = []

        def predict(self, images, state, force, task, noise=None, x_eq_history=None):
            self.noises.append(noise.clone())
            return {"x_eq": np.zeros((4, 6))}

    obs = {"images": {}, "state": None, "force_history": None, "task": "", "x_eq_steps": [np.zeros(3)]}
    runs = []
    for _ in range(2):
        fake = Fake()
        fn = predictor_policy(fake, seed=7, fixed_noise=fixed)
        for _ in range(3):
            fn(obs)
        runs.append(fake.noises)
    assert all(a.shape == (1, 4, 12) for a in runs[0])
    assert all(a.equal(b) for a, b in zip(*runs))  # the same seed draws the same noises
    same = [runs[0][0].equal(n) for n in runs[0][1:]]
    assert same == ([True, True] if fixed else [False, False])


def test_predictor_policy_scales_and_floors_the_emitted_stiffness():
    from types import SimpleNamespace

    from hardware.mujoco_fr3.evaluation.rollout import predictor_policy

    k = np.array([[100.0, 40.0, 600.0, 5.0, 6.0, 7.0], [250.0, 80.0, 500.0, 5.0, 6.0, 7.0]])

    class Fake:
        config = SimpleNamespace(chunk_size=2, max_action_dim=12)
        history_offsets = ()

        def predict(self, images, state, force, task, noise=None, x_eq_history=None):
            return {"x_eq": np.zeros((2, 6)), "log_k": np.log(k)}

    obs = {"images": {}, "state": None, "force_history": None, "task": "", "x_eq_steps": [np.zeros(3)]}
    np.testing.assert_array_equal(predictor_policy(Fake())(obs)["log_k"], np.log(k))  # default: as emitted
    got = np.exp(predictor_policy(Fake(), stiffness_scale=[3, 3, 1, 1, 1, 1])(obs)["log_k"])
    np.testing.assert_allclose(got, k * [3, 3, 1, 1, 1, 1], rtol=1e-12)
    got = np.exp(predictor_policy(Fake(), stiffness_floor=[300, 300, 0, 0, 0, 0])(obs)["log_k"])
    np.testing.assert_allclose(got, [[300, 300, 600, 5, 6, 7], [300, 300, 500, 5, 6, 7]], rtol=1e-12)
    got = np.exp(predictor_policy(Fake(), stiffness_scale=[2] + [1] * 5, stiffness_floor=[300] + [0] * 5)(obs)["log_k"])
    np.testing.assert_allclose(got[:, 0], [300, 500], rtol=1e-12)  # the floor after the scale
    with pytest.raises(ValueError, match="stiffness_scale: expected 6 finite factors > 0"):
        predictor_policy(Fake(), stiffness_scale=[0, 1, 1, 1, 1, 1])
    with pytest.raises(ValueError, match="stiffness_floor: expected 6 finite values >= 0"):
        predictor_policy(Fake(), stiffness_floor=[300, 300])


def test_rollout_metrics_count_false_contact_in_free_motion_only():
    from hardware.mujoco_fr3.evaluation import rollout_metrics

    # 10 samples: 4 in true contact, 6 in free motion of which 2 read above 2 N by the estimate
    f_true = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0, 6.0, 1.0, 7.0])
    f_est = np.array([0.5, 2.5, 1.9, 3.0, 0.0, 0.1, 4.0, 1.0, 2.4, 7.5])
    traces = {"f_est_norm": f_est, "f_est_normal": f_est, "f_true_norm": f_true, "f_true_normal": f_true,
              "cmd_log_k": np.log(np.full((3, 6), 100.0))}
    m = rollout_metrics(traces)
    assert m["false_contact_free"] == pytest.approx(2 / 6)
    assert m["contact_frac_est"] == pytest.approx(5 / 10) and m["contact_frac_true"] == pytest.approx(3 / 10)
    assert m["cmd_k_x"] == pytest.approx(100.0)
    # settled free motion: 50 ms (5 rows at 100 Hz) after the last true force, or before any
    assert m["false_contact_settled"] == pytest.approx(2 / 6)
    f_true2 = np.array([0.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    f_est2 = np.array([2.5, 3.0, 2.5, 0.0, 0.0, 0.0, 0.0, 2.1, 0.0, 0.0])
    m2 = rollout_metrics(traces | {"f_true_norm": f_true2, "f_est_norm": f_est2})
    assert m2["false_contact_free"] == pytest.approx(3 / 9)
    assert m2["false_contact_settled"] == pytest.approx(2 / 5)  # rows 0 and 6..9; row 2 is 10 ms after the touch
    assert rollout_metrics(traces | {"f_true_norm": f_true2, "f_est_norm": f_est2},
                           settle_s=0.08)["false_contact_settled"] == pytest.approx(1 / 2)  # rows 0 and 9
    traces["f_true_norm"] = np.full(10, 3.0)  # never free: no free motion to judge
    assert np.isnan(rollout_metrics(traces)["false_contact_free"])
    assert np.isnan(rollout_metrics(traces)["false_contact_settled"])


def test_rollout_cli_cells_are_the_evaluations_and_summarise_by_manner():
    from compliance.evaluation.profiles import PROFILES, evaluation_cells
    from pipelines.cli import _six
    from pipelines.try_rollout import evaluation_seeds, manner_summary

    prof = PROFILES["repro"]
    want = [(f"{c['referent']}-{c['manner']}", c["seed"]) for c in evaluation_cells(prof, ["ours"], [0], [])]
    assert evaluation_seeds(prof.n_per_cell) == want
    rows = [{"cell": "left-firmly", "success": 1.0, "removal": 0.6, "rms_est": 8.0, "cmd_k_x": 200.0},
            {"cell": "right-firmly", "success": 0.0, "removal": 0.2, "rms_est": 6.0, "cmd_k_x": 50.0},
            {"cell": "left-normally", "success": 1.0, "removal": 0.8, "rms_est": 5.0, "cmd_k_x": 100.0},
            {"cell": "right-normally", "success": 0.0, "removal": 0.4, "rms_est": 3.0, "cmd_k_x": 25.0}]
    s = manner_summary(rows)
    assert s["n"] == 4 and s["success"] == 2 and s["removal"] == pytest.approx(0.5)
    assert s["realized_force"]["firmly"] == pytest.approx(7.0) and s["realized_force"]["normally"] == pytest.approx(4.0)
    assert s["realized_force"]["d"] == pytest.approx(3.0 / np.sqrt(2.0))  # pooled SD sqrt(2)
    assert s["commanded_kx"]["firmly"] == pytest.approx(100.0) and s["commanded_kx"]["normally"] == pytest.approx(50.0)
    assert _six("3,3,1,1,1,1", "--x") == [3, 3, 1, 1, 1, 1] and _six(None, "--x") is None
    with pytest.raises(SystemExit, match="--stiffness-floor: expected 6 comma-separated numbers"):
        _six("300,300", "--stiffness-floor")
    with pytest.raises(ValueError, match="repeats: expected >= 1"):
        evaluation_seeds(0)


def test_rollout_constant_k_adjusts_a_pose_only_policys_stiffness_only():
    from hardware.mujoco_fr3.evaluation.rollout import FIXED_K
    from pipelines.try_rollout import rollout_constant_k

    fitted = [125.0, 60.0, 600.0, 5.0, 6.0, 7.0]
    np.testing.assert_allclose(rollout_constant_k(fitted, [3, 3, 1, 1, 1, 1]), [375, 180, 600, 5, 6, 7])
    np.testing.assert_allclose(rollout_constant_k(fitted, None, [300, 300, 0, 0, 0, 0]), [300, 300, 600, 5, 6, 7])
    np.testing.assert_allclose(rollout_constant_k(fitted), fitted)
    # a policy that emits K: the initial hold's Fixed-K constant, whatever the adjustment
    np.testing.assert_array_equal(rollout_constant_k(None, [3, 3, 1, 1, 1, 1]), FIXED_K)
