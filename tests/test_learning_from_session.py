"""Building a learning episode from a recorded demonstration (FakeRig session through real MCAP)."""

import numpy as np
import pytest

from compliance.identification.labels import ComplianceLabels
from compliance.learning.from_session import episode_from_session, force_history_indices, nearest_frames
from compliance.session import SessionKind, SessionSpec
from hardware.fake import FakeRig, FakeRigConfig
from hardware.recording import mcap_sink_factory, read_session
from hardware.rig import CameraConfig


def test_force_history_indices_end_at_the_frame_and_span_500_ms():
    idx = force_history_indices(np.array([0, 1000]), fs=1000.0)
    assert idx.shape == (2, 20)
    assert idx[1, -1] == 1000 and idx[1, 0] == 1000 - 475 and np.all(np.diff(idx[1]) == 25)
    assert np.all(idx[0] == 0)  # before the start: the first sample repeats


def test_nearest_frames_picks_the_closest():
    assert nearest_frames(np.array([0.0, 0.1, 0.2]), np.array([0.04, 0.06, 0.5])).tolist() == [0, 1, 2]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    path = tmp_path_factory.mktemp("s") / "demo.mcap"
    rig = FakeRig(FakeRigConfig(cameras=[CameraConfig("scene", 32, 24), CameraConfig("wrist", 32, 24)]))
    spec = SessionSpec("demo-op0-left-firmly-e00", SessionKind.DEMONSTRATION, 3, duration_s=3.0, operator="op0",
                       referent="left", manner="firmly")
    with rig:
        rig.record_session(spec, mcap_sink_factory(path))
    return read_session(path)


def _labels(rec, n_drop_end=0):
    idx = np.arange(299, rec.n_samples, 33)
    m = len(idx)
    rng = np.random.default_rng(0)
    return ComplianceLabels(t=rec.t[idx], frame_index=idx, log_k=rng.normal(5, 0.3, (m, 6)), d=np.zeros((m, 6)),
                            cond=np.ones((m, 6)), mask=rng.random((m, 6)) > 0.5, contact_R_base=np.eye(3),
                            contact_origin=np.zeros(3), planarity=0.01, sigma_f=np.ones(6),
                            k_bounds=np.array([[50.0] * 3 + [5.0] * 3, [1500.0] * 3 + [100.0] * 3]),
                            damping="critical")


def test_episode_aligns_state_action_and_labels_to_recorded_samples(demo):
    labels = _labels(demo)
    wrench = np.tile(np.arange(demo.n_samples, dtype=float)[:, None], (1, 6))
    ep = episode_from_session(demo, labels, wrench)
    m = len(ep.timestamp)
    assert 0 < m <= len(labels.t)
    idx = labels.frame_index[:m]
    np.testing.assert_allclose(ep.state[:, :7], demo["follower.q"][idx], rtol=1e-6)
    np.testing.assert_allclose(ep.force_history[:, -1, 0], idx.astype(np.float32))
    np.testing.assert_array_equal(ep.log_k_mask, labels.mask[:m])
    assert ep.images["scene"].shape[1:] == (24, 32, 3) and ep.task == "wipe the left mark firmly"


def test_missing_cameras_are_a_clear_error(demo):
    demo_no_cams = type(demo)(demo.metadata, demo.t, demo.channels, {}, demo.complete)
    with pytest.raises(ValueError, match="cameras .* not recorded"):
        episode_from_session(demo_no_cams, _labels(demo), np.zeros((demo.n_samples, 6)))


def test_trim_keeps_motion_onset_to_the_end_of_wiping():
    from compliance.learning.from_session import _between_hold_and_retract
    from compliance.session import Phase

    H, A, W, R = int(Phase.HOLD), int(Phase.APPROACH), int(Phase.WIPING), int(Phase.RETRACT)
    phase = np.array([H, H, A, W, H, W, R, R])  # a HOLD inside the episode stays
    np.testing.assert_array_equal(_between_hold_and_retract(phase), [0, 0, 1, 1, 1, 1, 0, 0])
    assert _between_hold_and_retract(np.array([W, W])).all()
    assert not _between_hold_and_retract(np.array([H, H])).any()


def test_trimmed_episode_starts_where_the_hold_ends(demo):
    from compliance.session import Phase

    labels = _labels(demo)
    wrench = np.zeros((demo.n_samples, 6))
    full = episode_from_session(demo, labels, wrench)
    trimmed = episode_from_session(demo, labels, wrench, trim_hold_and_retract=True)
    phase = np.rint(demo["phase"][labels.frame_index, 0]).astype(int)
    n_hold = int(np.argmax(phase != int(Phase.HOLD)))
    assert n_hold > 0 and len(trimmed.timestamp) < len(full.timestamp)
    np.testing.assert_allclose(trimmed.state[0], full.state[n_hold])
