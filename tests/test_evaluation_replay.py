"""Label replay: the stiffness schedule by hand, and a short real MuJoCo demonstration replayed."""

import numpy as np
import pytest

from compliance.identification.labels import K_BOUNDS, ComplianceLabels
from hardware.mujoco_fr3.evaluation.replay import compare_traces, label_stiffness_schedule, replay_labels


def _labels(log_k, mask, idx):
    m = len(idx)
    z = np.zeros((m, 6))
    return ComplianceLabels(t=np.asarray(idx) * 1e-3, frame_index=np.asarray(idx), log_k=np.asarray(log_k, float), d=z,
                            cond=z, mask=np.asarray(mask, bool), contact_R_base=np.eye(3),
                            contact_origin=np.zeros(3), planarity=0.0, sigma_f=np.zeros(6),
                            k_bounds=np.stack(K_BOUNDS), damping="critical")


def test_schedule_fill_and_hold():
    lk = np.log(np.array([[100.0] * 6, [200.0] * 6, [400.0] * 6, [800.0] * 6]))
    mask = np.ones((4, 6), bool)
    mask[1, 0] = mask[2, 0] = False  # axis 0: only labels 0 and 3 valid
    mask[:, 5] = False  # axis 5: none valid -> prior
    lab = _labels(lk, mask, [10, 20, 30, 40])
    K = label_stiffness_schedule(lab, 50, fill="nearest")
    assert K[0, 1] == pytest.approx(100) and K[19, 1] == pytest.approx(100) and K[20, 1] == pytest.approx(200)
    assert K[49, 1] == pytest.approx(800)
    # label 1 (sample 20) nearest valid is label 0; label 2 (sample 30) nearest valid is label 3
    assert K[25, 0] == pytest.approx(100) and K[35, 0] == pytest.approx(800)
    assert K[:, 5] == pytest.approx(np.sqrt(5.0 * 100.0))
    Km = label_stiffness_schedule(lab, 50, fill="median")
    assert Km[25, 0] == pytest.approx(np.sqrt(100 * 800))
    Ki = label_stiffness_schedule(lab, 50, interpolate=True)
    assert Ki[15, 1] == pytest.approx(np.exp(0.5 * (np.log(100) + np.log(200))))
    with pytest.raises(ValueError, match="fill"):
        label_stiffness_schedule(lab, 50, fill="zero")
    with pytest.raises(ValueError, match="frame_index"):
        label_stiffness_schedule(lab, 30)


def test_compare_traces():
    a = np.array([1.0, 2.0, 3.0, 4.0])
    rms, corr = compare_traces(a, 2 * a, np.ones(4, bool))
    assert rms == pytest.approx(np.sqrt(np.mean(a**2))) and corr == pytest.approx(1.0)


@pytest.mark.slow
def test_replay_reproduces_demonstrated_normal_force(tmp_path):
    from compliance.identification import labels_from_recording
    from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig
    from hardware.recording import mcap_sink_factory, read_session
    from compliance.session import SessionSpec

    rig = MujocoRig(MujocoRigConfig(cameras=[]))
    rig.connect()
    spec = SessionSpec("replay-demo", "demonstration", seed=3, duration_s=12.0, operator="alice", referent="left",
                       manner="firmly", cameras=False)
    rig.record_session(spec, mcap_sink_factory(tmp_path / "demo.mcap"))
    rec = read_session(tmp_path / "demo.mcap")
    labels = labels_from_recording(rec, sigma_f=np.array([0.726, 0.418, 0.461, 0.275, 0.434, 0.155]),
                                   wrench_source="truth")
    r = replay_labels(rig, rec, labels)
    print(r.summary())
    assert r.contact.sum() > 3000
    # measured: correlation 0.97, RMS 1.2 N on a mean demonstrated force of 8.1 N
    assert r.correlation > 0.8
    assert r.rms_error < 0.35 * r.mean_demo
    assert abs(r.mean_replay - r.mean_demo) < 0.25 * r.mean_demo
    # The equilibrium twist J(q_l) dq_l is the rate of the recorded leader pose (the same TCP frame).
    q_l, dq_l, p_l = rec["leader.q"], rec["leader.dq"], rec["leader.pose"][:, :3]
    k = np.arange(2000, 8000, 500)
    v = np.stack([rig.fr3.tcp_jacobian(q_l[i]) @ dq_l[i] for i in k])[:, :3]
    v_fd = (p_l[k + 1] - p_l[k - 1]) / (rec.t[k + 1] - rec.t[k - 1])[:, None]
    np.testing.assert_allclose(v, v_fd, atol=2e-3)
    r0 = replay_labels(rig, rec, labels, equilibrium_velocity=False)
    print("without the equilibrium twist:", r0.summary())
    assert r0.rms_error != r.rms_error
    rig.disconnect()
