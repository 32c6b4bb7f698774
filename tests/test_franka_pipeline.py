"""The Dagster recording asset on real-arm hardware: FrankaRigResource against franky-sim's two-arm server."""

import dagster as dg
import numpy as np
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


CHAIN = [(["payload_calibration"], None), (["wrench_dynamics"], None), (["rff_bias_model"], None),
         (["free_space_noise_floor"], None), (["session_wrench_bias"], "demos"), (["estimated_wrench"], "demos"),
         (["contact_frames"], None), (["compliance_labels"], "demos"), (["lerobot_dataset"], None)]


def _failure_message(res) -> str:
    """The user-code error of each failed step (Dagster wraps it as the error's cause)."""
    out = []
    for e in res.all_events:
        if e.is_step_failure:
            err = e.step_failure_data.error
            out.append((err.cause or err).message.strip())
    return " | ".join(out)


@pytest.fixture(scope="module")
def chain(server, tmp_path_factory):
    """Static calibration, sweeps and three demonstrations recorded through FrankaRig, then every
    identification asset up to the dataset. Returns (outcome per (asset, partition), metadata, data dir, demos)."""
    leader, follower = server
    rig = FrankaRigResource(leader_address=leader, follower_address=follower, realtime="ignore",
                            tcp_offset=0.1, tau_ext_source="residual",
                            settings={"calibration_hold_s": 0.6, "calibration_amplitude_rad": 0.05,
                                      "max_joint_velocity_rad_s": 1.0, "demo_hold_s": 1.2})
    data = tmp_path_factory.mktemp("franka_chain") / "data"
    defs = build_definitions(str(data), rig=rig)
    storage = ProjectStorage(base_dir=str(data))
    plan = CampaignPlan(sweeps_per_speed=2, held_out_sweeps_per_speed=1, sweep_duration_s=2.0,
                        operators=("op0",), demonstration_duration_s=2.5, cameras=False)
    job = defs.resolve_implicit_global_asset_job_def()
    outcome, meta = {}, {}
    with dg.instance_for_test() as instance:
        ids = register_plan(plan, storage, instance)
        demos = [i for i in ids if i.startswith("demo-")][:3]
        for sid in [i for i in ids if not i.startswith("demo-")] + demos:
            res = job.execute_in_process(instance=instance, partition_key=sid, raise_on_error=False,
                                         asset_selection=[dg.AssetKey("recorded_session")])
            assert res.success, (sid, _failure_message(res))
        for names, partitions in CHAIN:
            for key in (demos if partitions else [None]):
                res = job.execute_in_process(instance=instance, partition_key=key, raise_on_error=False,
                                             asset_selection=[dg.AssetKey(n) for n in names])
                outcome[(names[0], key)] = "ok" if res.success else _failure_message(res)
                ev = instance.get_latest_materialization_event(dg.AssetKey(names[0]))
                if res.success and ev is not None:
                    meta[(names[0], key)] = {k: v.value for k, v in ev.asset_materialization.metadata.items()}
    print("franka chain:", {f"{k[0]}[{k[1]}]" if k[1] else k[0]: v for k, v in outcome.items()})
    return outcome, meta, data, demos


def _labels(data, sid):
    import pickle

    with open(data / "assets" / "compliance_labels" / f"{sid}.pkl", "rb") as f:
        return pickle.load(f)


def test_identification_chain_materializes_on_real_adapter_recordings(chain):
    outcome, meta, data, demos = chain
    for name in ("payload_calibration", "wrench_dynamics", "rff_bias_model", "free_space_noise_floor",
                 "contact_frames"):
        assert outcome[(name, None)] == "ok", (name, outcome[(name, None)])
    for name in ("session_wrench_bias", "estimated_wrench", "compliance_labels"):
        for sid in demos:
            assert outcome[(name, sid)] == "ok", (name, sid, outcome[(name, sid)])
    assert "true_mass_kg" not in meta[("payload_calibration", None)]  # no simulator truth from a real adapter
    for sid in demos:
        lab = _labels(data, sid)
        assert lab.mask.shape[0] > 50
        # Every label carries why it is kept or masked.
        assert {"cond_ok", "e_ok", "f_ok", "contact"} <= set(lab.mask_terms)
        np.testing.assert_array_equal(lab.mask, np.logical_and.reduce([lab.mask_terms[k] for k in lab.mask_terms]))
        assert meta[("compliance_labels", sid)]["masked_because"]


def test_dataset_fails_naming_the_session_without_cameras(chain):
    outcome, _, _, demos = chain
    message = outcome[("lerobot_dataset", None)]
    assert message != "ok" and "cameras" in message and any(sid in message for sid in demos), message


def test_no_contact_means_every_label_masked(chain):
    outcome, _, data, demos = chain
    for sid in demos:
        lab = _labels(data, sid)
        assert not lab.mask.any(), (sid, lab.mask.sum(0))
