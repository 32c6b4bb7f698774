"""The typed rig settings record: round trip through the stored JSON, clear errors on missing fields."""

import json

import numpy as np
import pytest

from compliance.session import (
    CouplingGains, PayloadTruth, RigSettings, SessionKind, SessionMetadata, SessionSpec, SimulatorTruth,
)
from hardware.fake import FakeRig, FakeRigConfig

K_Q = [600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0]
D_Q = [30.0, 30.0, 30.0, 30.0, 10.0, 10.0, 5.0]


def _sim_settings() -> RigSettings:
    return RigSettings(
        kind="mujoco_fr3", control_hz=1000, tcp_offset_m=0.12,
        coupling=CouplingGains(K_Q, D_Q, 1.0, 1.0, leader_slew_rad_s=2.0),
        cameras=({"name": "scene", "width": 96, "height": 64},),
        software={"mujoco": "9.9"},
        simulator_truth=SimulatorTruth(PayloadTruth(0.3, (0.0, 0.0, 0.05)), np.eye(3), (0.5, 0.0, 0.3), 7),
    )


def test_round_trip_through_json():
    st = _sim_settings()
    back = RigSettings.from_dict(json.loads(json.dumps(st.to_dict())))
    assert back == st
    assert back.cameras[0].width == 96 and back.coupling.K_q[4] == 250.0
    assert back.simulator_truth.payload.mass_kg == 0.3
    np.testing.assert_array_equal(back.simulator_truth.board_rotation, np.eye(3))


def test_missing_fields_are_named():
    d = _sim_settings().to_dict()
    del d["tcp_offset_m"]
    with pytest.raises(ValueError, match=r"rig settings: missing field 'tcp_offset_m'"):
        RigSettings.from_dict(d)
    d = _sim_settings().to_dict()
    del d["coupling"]["D_q"]
    with pytest.raises(ValueError, match=r"coupling: missing field 'D_q'"):
        RigSettings.from_dict(d)
    d = _sim_settings().to_dict()
    del d["simulator_truth"]["payload"]["mass_kg"]
    with pytest.raises(ValueError, match=r"payload: missing field 'mass_kg'"):
        RigSettings.from_dict(d)
    with pytest.raises(ValueError, match=r"kind: expected one of"):
        RigSettings.from_dict({**_sim_settings().to_dict(), "kind": "ur5"})
    with pytest.raises(ValueError, match=r"coupling.K_q: expected 7 numbers, found 6"):
        CouplingGains(K_Q[:6], D_Q, 1.0, 1.0)


def test_metadata_of_an_untyped_recording_names_the_session():
    spec = SessionSpec("sweep-slow-s000", SessionKind.FREE_SPACE_SWEEP, seed=0)
    rec = SessionMetadata(spec, FakeRig().settings, "0").to_record()
    assert SessionMetadata.from_record(rec).rig == FakeRig().settings
    rec["rig"] = json.dumps({"name": "franka_fr3", "config": {"tcp_offset": 0.1}})
    with pytest.raises(ValueError, match=r"session sweep-slow-s000: rig settings: missing field 'kind'"):
        SessionMetadata.from_record(rec)
    with pytest.raises(TypeError, match="rig: expected RigSettings"):
        SessionMetadata(spec, {"name": "fake"}, "0")


def test_every_rig_writes_the_same_record():
    from hardware.franka import FrankaRig, FrankaRigConfig
    from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig

    rigs = [FakeRig(FakeRigConfig(tcp_offset=0.05)),
            FrankaRig(FrankaRigConfig(leader_address="127.0.0.1", follower_address="127.0.0.2", tcp_offset=0.05)),
            MujocoRig(MujocoRigConfig())]
    for rig in rigs:  # readable while disconnected
        st = rig.settings
        assert RigSettings.from_dict(json.loads(json.dumps(st.to_dict()))) == st, rig.name
        assert st.control_hz == 1000.0 and len(st.coupling.K_q) == 7
        assert st.software["free-compliance"] is not None
        assert [(c.name, c.width) for c in st.cameras] == [(c.name, c.width) for c in rig.config.cameras]
    assert [r.settings.kind for r in rigs] == ["fake", "franka_fr3", "mujoco_fr3"]
    assert [r.settings.simulator_truth is None for r in rigs] == [True, True, False]
    assert rigs[0].settings.tcp_offset_m == rigs[1].settings.tcp_offset_m == 0.05
