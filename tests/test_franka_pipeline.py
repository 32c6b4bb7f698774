"""The Dagster recording asset on real-arm hardware: FrankaRigResource against franky-sim's two-arm server."""

import dagster as dg
import pytest

pytest.importorskip("pylibfranka")
pytest.importorskip("franky_sim")

from compliance.session import STATE_CHANNELS, SessionKind  # noqa: E402
from hardware.campaign import CampaignPlan  # noqa: E402
from hardware.recording import read_session  # noqa: E402
from pipelines.campaign import register_plan  # noqa: E402
from pipelines.definitions import build_definitions  # noqa: E402
from resources.rig import FrankaRigResource  # noqa: E402
from resources.storage import ProjectStorage  # noqa: E402
from tests.test_franka_rig import _kill, _start_server  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore:FR3 control host is not real-time capable")]


@pytest.fixture(scope="module")
def server():
    proc, leader, follower = _start_server(7)
    yield leader, follower
    _kill(proc)


def test_each_session_kind_records_through_the_asset(server, tmp_path):
    leader, follower = server
    rig = FrankaRigResource(leader_address=leader, follower_address=follower, realtime="ignore",
                            tcp_offset=0.1, tau_ext_source="residual",
                            settings={"calibration_hold_s": 0.1, "calibration_amplitude_rad": 0.025,
                                      "max_joint_velocity_rad_s": 1.0})
    data = str(tmp_path / "data")
    defs = build_definitions(data, rig=rig)
    storage = ProjectStorage(base_dir=data)
    plan = CampaignPlan(sweeps_per_speed=1, held_out_sweeps_per_speed=0, sweep_duration_s=0.6,
                        operators=("op0",), demonstration_duration_s=1.5, cameras=False)
    job = defs.resolve_implicit_global_asset_job_def()
    with dg.instance_for_test() as instance:
        ids = register_plan(plan, storage, instance)
        picked = {SessionKind.STATIC_CALIBRATION: "calib-s000", SessionKind.FREE_SPACE_SWEEP: "sweep-slow-s000",
                  SessionKind.DEMONSTRATION: "demo-op0-left-firmly-e00"}
        assert set(picked.values()) <= set(ids)
        for kind, sid in picked.items():
            res = job.execute_in_process(instance=instance, partition_key=sid,
                                         asset_selection=[dg.AssetKey("recorded_session")])
            assert res.success, sid
            rec = read_session(storage.session_path(sid))
            assert rec.complete and rec.spec.kind is kind
            assert set(STATE_CHANNELS) <= set(rec.channels)
            assert rec.metadata.rig.kind == "franka_fr3" and rec.metadata.rig.simulator_truth is None
            assert rec.n_samples > 100
