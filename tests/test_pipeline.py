"""The Dagster code location: graph shape, campaign registration, one partition end to end."""

import contextlib
import dataclasses
import json
import os
from pathlib import Path

import dagster as dg
import numpy as np
import pytest

from compliance.session import SessionKind
from hardware.campaign import CampaignPlan
from pipelines.campaign import register_plan
from pipelines.cli import QUIET
from pipelines.definitions import build_definitions, defs
from resources.rig import FakeRigResource
from resources.storage import ProjectStorage

SNAPSHOT = Path(__file__).parent / "snapshots" / "asset_graph.json"


def graph_snapshot(d: dg.Definitions) -> dict:
    graph = d.resolve_asset_graph()
    nodes = {}
    for key in sorted(graph.get_all_asset_keys(), key=lambda k: k.to_user_string()):
        node = graph.get(key)
        nodes[key.to_user_string()] = {
            "deps": sorted(p.to_user_string() for p in node.parent_keys),
            "partitions": type(node.partitions_def).__name__ if node.partitions_def else None,
            "group": node.group_name,
            "checks": sorted(c.name for c in node.check_keys),
        }
    return {
        "assets": nodes,
        "jobs": sorted(j.name for j in d.resolve_all_job_defs() if not j.name.startswith("__")),
        "schedules": sorted(s.name for s in (d.schedules or [])),
        "sensors": sorted(s.name for s in (d.sensors or [])),
    }


def test_asset_graph_snapshot():
    snap = graph_snapshot(defs)
    if os.environ.get("UPDATE_SNAPSHOTS") == "1" or not SNAPSHOT.exists():
        SNAPSHOT.write_text(json.dumps(snap, indent=2, sort_keys=True) + "\n")
        if os.environ.get("UPDATE_SNAPSHOTS") != "1":
            pytest.fail(f"snapshot written to {SNAPSHOT}; review and commit it")
    assert snap == json.loads(SNAPSHOT.read_text()), "asset graph changed; rerun with UPDATE_SNAPSHOTS=1"


def test_definitions_validate():
    dg.Definitions.validate_loadable(defs)


def test_campaign_ids_are_stable_and_unique():
    plan = CampaignPlan()
    ids = [s.session_id for s in plan.sessions()]
    assert len(ids) == len(set(ids))
    assert [s.seed for s in plan.sessions()] == [s.seed for s in CampaignPlan().sessions()]
    assert sum(s.held_out for s in plan.sessions()) == 2
    assert ids[0] == "calib-s000" and "demo-op1-right-firmly-e00" in ids


def test_campaign_holdbacks_reach_demonstrations_only_and_are_validated():
    specs = dataclasses.replace(CampaignPlan(), holdbacks_per_s=0.4).sessions()
    assert {s.holdbacks_per_s for s in specs if s.kind is SessionKind.DEMONSTRATION} == {0.4}
    assert {s.holdbacks_per_s for s in specs if s.kind is not SessionKind.DEMONSTRATION} == {0.0}
    # Hold-backs change what a demonstration records, so its fingerprint too.
    assert CampaignPlan().sessions()[-1].fingerprint() != specs[-1].fingerprint()
    with pytest.raises(ValueError, match="holdbacks_per_s: expected a rate in \\[0, 5\\] per s, found -1"):
        CampaignPlan(holdbacks_per_s=-1.0)


@pytest.fixture()
def instance(tmp_path):
    with dg.instance_for_test() as inst:
        yield inst


def test_session_partition_materializes_and_rerecords_identically(tmp_path, instance):
    data = tmp_path / "data"
    d = build_definitions(str(data), rig=FakeRigResource())
    storage = ProjectStorage(base_dir=str(data))
    plan = CampaignPlan(calibration_sessions=1, sweeps_per_speed=1, held_out_sweeps_per_speed=0,
                        sweep_duration_s=1.0, operators=("op0",), demonstration_duration_s=2.0, camera_px=32)
    ids = register_plan(plan, storage, instance)
    assert set(instance.get_dynamic_partitions("sessions")) == set(ids)
    job = d.resolve_implicit_global_asset_job_def()
    sid = "demo-op0-left-firmly-e00"
    key = dg.AssetKey("recorded_session")
    from hardware.recording import read_session

    res = job.execute_in_process(instance=instance, partition_key=sid, asset_selection=[key])
    assert res.success
    path = storage.session_path(sid)
    first = read_session(path)
    mat = instance.get_latest_materialization_event(key).asset_materialization
    assert mat.partition == sid and mat.metadata["samples"].value == first.n_samples > 1000
    assert first.complete and first.spec.instruction == "wipe the left mark firmly"
    assert first.cameras["scene"].decode(0).shape == (32, 32, 3)  # the registered spec's frame size
    # Re-running the partition re-records exactly that session (deterministic for its seed).
    res = job.execute_in_process(instance=instance, partition_key=sid, asset_selection=[key])
    assert res.success
    second = read_session(path)
    assert second.channels.keys() == first.channels.keys()
    for name in first.channels:
        np.testing.assert_array_equal(first[name], second[name], err_msg=name)


@pytest.mark.slow
def test_partition_rerun_from_a_fresh_process_reproduces_the_campaign_file(tmp_path, monkeypatch):
    """A demonstration recorded for its campaign, then re-materialized by `dagster asset materialize` in a
    process without the campaign's environment: the same MCAP, byte for byte (the spec fixes the cameras)."""
    import subprocess
    import sys

    from resources.rig import MujocoRigResource
    from resources.storage import PROJECT_ROOT

    home, data = tmp_path / "dagster_home", tmp_path / "data"
    home.mkdir()
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    monkeypatch.setenv("FREE_COMPLIANCE_CAMERA_PX", "96")  # what the demo CLI used to set: must not matter
    storage = ProjectStorage(base_dir=str(data))
    plan = CampaignPlan(calibration_sessions=0, sweeps_per_speed=0, held_out_sweeps_per_speed=0, operators=("op0",),
                        demonstration_duration_s=12.0, camera_px=32)
    sid = "demo-op0-left-firmly-e00"
    with dg.DagsterInstance.from_config(str(home)) as instance:
        register_plan(plan, storage, instance)
        job = build_definitions(str(data), rig=MujocoRigResource()).resolve_implicit_global_asset_job_def()
        assert job.execute_in_process(instance=instance, partition_key=sid,
                                      asset_selection=[dg.AssetKey("recorded_session")]).success
    path = storage.session_path(sid)
    campaign_bytes = path.read_bytes()
    env = {k: v for k, v in os.environ.items() if not k.startswith("FREE_COMPLIANCE_")}
    env.update(DAGSTER_HOME=str(home), FREE_COMPLIANCE_DATA=str(data))
    cmd = [sys.executable, "-m", "dagster", "asset", "materialize", "-m", "pipelines.definitions",
           "--select", "recorded_session", "--partition", sid]
    out = subprocess.run(cmd, cwd=PROJECT_ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    from hardware.recording import read_session

    assert read_session(path).cameras["wrist"].decode(0).shape == (32, 32, 3)
    assert path.read_bytes() == campaign_bytes


def test_sensor_requests_each_registered_session_once(tmp_path, instance):
    from pipelines.campaign import campaign_recording_sensor

    data = tmp_path / "data"
    storage = ProjectStorage(base_dir=str(data))
    ids = register_plan(CampaignPlan(operators=("op0",)), storage, instance)
    ctx = dg.build_sensor_context(instance=instance, resources={"storage": storage})
    requests = campaign_recording_sensor(ctx)
    assert sorted(r.partition_key for r in requests) == sorted(ids)
    assert len({r.run_key for r in requests}) == len(ids)


def test_unregistered_partition_fails_with_how_to(tmp_path, instance):
    data = tmp_path / "data"
    d = build_definitions(str(data), rig=FakeRigResource())
    instance.add_dynamic_partitions("sessions", ["demo-op9-left-firmly-e00"])
    job = d.resolve_implicit_global_asset_job_def()
    res = job.execute_in_process(instance=instance, partition_key="demo-op9-left-firmly-e00",
                                 asset_selection=[dg.AssetKey("recorded_session")], raise_on_error=False)
    assert not res.success
    failure = [e for e in res.all_events if e.is_step_failure][0]
    assert "register_campaign" in str(failure.step_failure_data.error.message)


def test_object_store_url_as_storage(instance):
    """An fsspec URL (here the in-memory filesystem) works as the storage base directory."""
    from upath import UPath

    from hardware.recording import read_session

    base = "memory://free-compliance-test"
    d = build_definitions(base, rig=FakeRigResource())
    storage = ProjectStorage(base_dir=base)
    plan = CampaignPlan(sweeps_per_speed=1, held_out_sweeps_per_speed=0, sweep_duration_s=1.0, operators=("op0",),
                        demonstration_duration_s=2.0)
    register_plan(plan, storage, instance)
    job = d.resolve_implicit_global_asset_job_def()
    res = job.execute_in_process(instance=instance, partition_key="calib-s000",
                                 asset_selection=[dg.AssetKey("recorded_session")])
    assert res.success
    path = storage.session_path("calib-s000")
    assert path.protocol == "memory" and path.exists()
    with storage.local_file(path) as local:
        assert read_session(local).complete
    assert UPath(base, "assets", "recorded_session", "calib-s000.pkl").exists()
    res = job.execute_in_process(instance=instance, asset_selection=[dg.AssetKey("payload_calibration")])
    assert res.success and UPath(base, "assets", "payload_calibration.pkl").exists()


def test_demo_stages_follow_dependencies_and_group_by_partitions():
    from pipelines.cli import materialization_stages

    graph = defs.resolve_asset_graph()
    stages = materialization_stages(defs, exclude={dg.AssetKey("recorded_session")})
    seen: set = {dg.AssetKey("recorded_session")}
    stage_of = {k: i for i, st in enumerate(stages) for k in st.keys}

    def upstream(i):
        out, todo = set(), [i]
        while todo:
            for j in stages[todo.pop()].after:
                out.add(j)
                todo.append(j)
        return out

    for i, st in enumerate(stages):
        assert all(j < i for j in st.after), i  # the list itself is a valid sequential order
        for k in st.keys:
            node = graph.get(k)
            assert node.partitions_def == st.partitions, k
            # every parent ran in a stage this one waits for, or earlier in this one (a run orders its steps)
            assert set(node.parent_keys) <= seen | set(st.keys), k
            for p in node.parent_keys:
                if p in stage_of:
                    assert stage_of[p] == i or stage_of[p] in upstream(i), (k, p)
        seen |= set(st.keys)
    assert seen == set(graph.get_all_asset_keys())
    assert any(dg.AssetKey("payload_calibration") in st.keys and st.partitions is None and not st.after
               for st in stages)
    # the reference rollouts do not hold the training back, nor the training them
    ref, train = stage_of[dg.AssetKey("reference_rollouts")], stage_of[dg.AssetKey("trained_policies")]
    assert ref != train and ref not in upstream(train) and train not in upstream(ref)


def test_each_recording_is_decoded_once_until_rewritten(tmp_path):
    from assets.recording import RecordingCache
    from compliance.session import SessionKind, SessionRef, SessionSpec
    from hardware.fake import FakeRig
    from hardware.recording import mcap_sink_factory

    spec = SessionSpec("sweep-slow-s000", SessionKind.FREE_SPACE_SWEEP, seed=1, duration_s=1.0, cameras=False)
    path = tmp_path / "sessions" / "sweep-slow-s000.mcap"
    path.parent.mkdir()

    def record():
        with FakeRig() as rig:
            rig.record_session(spec, mcap_sink_factory(path))
        return SessionRef(spec.session_id, str(path), spec, 1000, 1.0, path.stat().st_size, True)

    ref = record()
    cache = RecordingCache(max_bytes=2**30)
    first = cache.get(ref)
    assert cache.get(ref) is first and cache.decodes == 1
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 10**9))  # a re-recorded file
    assert cache.get(ref) is not first and cache.decodes == 2
    tiny = RecordingCache(max_bytes=1)  # over budget: only the latest stays
    tiny.get(ref)
    tiny.get(ref)
    assert tiny.decodes == 1


def test_project_instance_has_telemetry_off(tmp_path, monkeypatch):
    from pipelines.cli import ensure_dagster_home

    home = tmp_path / "home"
    monkeypatch.setenv("DAGSTER_HOME", str(home))
    assert ensure_dagster_home() == home
    with dg.DagsterInstance.from_config(str(home)) as instance:
        assert not instance.telemetry_enabled
    # An existing instance file keeps its settings and gains the telemetry section once.
    (home / "dagster.yaml").write_text("run_monitoring:\n  enabled: true")
    ensure_dagster_home()
    ensure_dagster_home()
    text = (home / "dagster.yaml").read_text()
    assert text.count("telemetry:") == 1 and "run_monitoring:" in text
    with dg.DagsterInstance.from_config(str(home)) as instance:
        assert not instance.telemetry_enabled


def test_demo_console_keeps_library_output_in_the_log(tmp_path, capfd):
    import logging
    import subprocess
    import sys

    from pipelines.cli import console_to_log

    log = tmp_path / "logs" / "console.log"
    # A library's log handler, set up at import time on the process's stderr descriptor.
    library = logging.getLogger("a_library")
    handler = logging.StreamHandler(open(2, "w", buffering=1, closefd=False))
    library.addHandler(handler)
    with console_to_log(log) as term:
        print("Map: 100%|##########| 40/40")  # Python print (datasets, lerobot)
        library.warning("Loading the backbone")  # Python logging
        os.write(2, b"[libsvtav1] encoder banner\n")  # C library on fd 2
        subprocess.run([sys.executable, "-c", "print('ffmpeg version 7')"], check=True)  # a child process
        term.write("stage 1/3 100%\n")
    library.removeHandler(handler)
    out, err = capfd.readouterr()
    assert "stage 1/3 100%" in err
    for chatter in ("Map:", "Loading the backbone", "libsvtav1", "ffmpeg version"):
        assert chatter not in out + err and chatter in log.read_text()
    print("after")  # the real console is back
    assert capfd.readouterr().out == "after\n"


class _NoContactFakeRig(FakeRigResource):
    """The fake rig with its synthetic contact force off: demonstrations never touch anything."""

    def build_rig(self, spec=None):
        from hardware.fake import FakeRig, FakeRigConfig

        return FakeRig(FakeRigConfig(cameras=self.cameras(spec), contact_force_n={"normally": 0.0, "firmly": 0.0},
                                     friction_coefficient=0.0))


@pytest.mark.slow
def test_demonstrations_without_contact_get_fully_masked_labels_saying_why(tmp_path, instance):
    data = tmp_path / "data"
    d = build_definitions(str(data), rig=_NoContactFakeRig())
    plan = CampaignPlan(sweeps_per_speed=2, held_out_sweeps_per_speed=1, sweep_duration_s=4.0, operators=("op0",),
                        demonstration_duration_s=4.0, cameras=False)
    ids = register_plan(plan, ProjectStorage(base_dir=str(data)), instance)
    job = d.resolve_implicit_global_asset_job_def()
    demos = [i for i in ids if i.startswith("demo-")][:2]
    for sid in [i for i in ids if not i.startswith("demo-")] + demos:
        assert job.execute_in_process(instance=instance, partition_key=sid, run_config=QUIET,
                                      asset_selection=[dg.AssetKey("recorded_session")]).success
    stages = [(["payload_calibration", "wrench_dynamics", "rff_bias_model", "free_space_noise_floor"], [None]),
              (["session_wrench_bias", "estimated_wrench"], demos), (["contact_frames"], [None]),
              (["compliance_labels"], demos)]
    because = {}
    for names, keys in stages:
        for key in keys:
            assert job.execute_in_process(instance=instance, partition_key=key, run_config=QUIET,
                                          asset_selection=[dg.AssetKey(n) for n in names]).success, (names, key)
            if names == ["compliance_labels"]:
                ev = instance.get_latest_materialization_event(dg.AssetKey("compliance_labels"))
                because[key] = ev.asset_materialization.metadata["masked_because"].value
    frames = instance.get_latest_materialization_event(dg.AssetKey("contact_frames")).asset_materialization
    assert frames.metadata["sessions_without_frame"].value == 2
    import pickle

    for sid in demos:
        lab = pickle.loads((data / "assets" / "compliance_labels" / f"{sid}.pkl").read_bytes())
        assert lab.mask.shape[0] > 50 and not lab.mask.any()
        assert not lab.mask_terms["contact_frame"].any()
        assert sid in because[sid] and "no contact frame" in because[sid] and "firm contact" in because[sid]


def test_run_stages_waits_for_dependencies_runs_independent_stages_together_and_stops_on_failure(monkeypatch, tmp_path):
    import io
    import threading
    import time as _time

    import pipelines.executors as ex
    from pipelines.cli import Stage, run_stages

    log, active, peak = [], set(), [0]
    lock = threading.Lock()

    def fake_run_partitions(keys, partition_keys, instance, run_config=None, on_done=None):
        name = keys[0].to_user_string()
        with lock:
            log.append(("start", name))
            active.add(name)
            peak[0] = max(peak[0], len(active))
        _time.sleep(0.2)
        with lock:
            active.discard(name)
            log.append(("end", name))
        ok = name != "bad"
        return [ex.PartitionRun(None, f"run-{name}", ok, [] if ok else ["boom"])]

    monkeypatch.setattr(ex, "run_partitions", fake_run_partitions)
    monkeypatch.setattr(ex, "shared_log_handlers", lambda instance: contextlib.nullcontext())
    K = dg.AssetKey
    stages = [Stage([K("a")], None, frozenset()), Stage([K("b")], None, frozenset({0})),
              Stage([K("c")], None, frozenset({0})), Stage([K("d")], None, frozenset({1, 2}))]
    assert run_stages(stages, None, ["0"], io.StringIO(), tmp_path / "log")
    pos = {e: i for i, e in enumerate(log)}
    assert pos[("end", "a")] < pos[("start", "b")] and pos[("end", "a")] < pos[("start", "c")]
    assert pos[("end", "b")] < pos[("start", "d")] and pos[("end", "c")] < pos[("start", "d")]
    assert peak[0] == 2  # b and c side by side

    log.clear()
    out = io.StringIO()
    stages = [Stage([K("bad")], None, frozenset()), Stage([K("after_bad")], None, frozenset({0})),
              Stage([K("free")], None, frozenset())]
    assert not run_stages(stages, None, ["0"], out, tmp_path / "log")
    assert ("start", "after_bad") not in log and ("end", "free") in log
    assert "materializing bad (unpartitioned) failed" in out.getvalue() and "boom" in out.getvalue()


def test_run_stages_resume_runs_only_what_has_no_materialization(monkeypatch, tmp_path):
    import io

    import pipelines.executors as ex
    from pipelines.cli import Stage, run_stages

    calls = []

    def fake_run_partitions(keys, partition_keys, instance, run_config=None, on_done=None):
        calls.append(([k.to_user_string() for k in keys], [str(p) for p in partition_keys]))
        return [ex.PartitionRun(p, "run", True, []) for p in partition_keys]

    monkeypatch.setattr(ex, "run_partitions", fake_run_partitions)
    parts = dg.StaticPartitionsDefinition(["p0", "p1"])
    K = dg.AssetKey
    with dg.instance_for_test() as instance:
        instance.report_runless_asset_event(dg.AssetMaterialization(asset_key=K("train"), partition="p0"))
        instance.report_runless_asset_event(dg.AssetMaterialization(asset_key=K("done")))
        stages = [Stage([K("done")], None, frozenset()), Stage([K("train"), K("roll")], parts, frozenset()),
                  Stage([K("tables")], None, frozenset({0, 1}))]
        assert run_stages(stages, instance, ["0"], io.StringIO(), tmp_path / "log", resume=True)
        assert sorted(calls) == [(["roll"], ["p0"]), (["tables"], ["None"]), (["train", "roll"], ["p1"])]
        calls.clear()
        assert run_stages(stages, instance, ["0"], io.StringIO(), tmp_path / "log")
        assert len(calls) == 3 and (["train", "roll"], ["p0", "p1"]) in calls


def test_policy_partitions_with_a_frozen_force_variant_start_first(monkeypatch):
    """The partitions that also run the frozen-force rollouts (twice the work) are started first, so
    on two cores the longest job does not run alone at the end."""
    from pipelines.cli import longest_first, partition_cost

    monkeypatch.setenv("FREE_COMPLIANCE_PROFILE", "demo")
    part = dg.MultiPartitionsDefinition({"policy": dg.StaticPartitionsDefinition(["fixed_k", "hybrid", "ours"]),
                                         "seed": dg.StaticPartitionsDefinition(["0", "1"])})
    keys = part.get_partition_keys()
    ordered = longest_first(keys)
    assert [k.keys_by_dimension["policy"] for k in ordered[:2]] == ["ours", "ours"]
    assert sorted(map(str, ordered)) == sorted(map(str, keys))
    assert [partition_cost(k) for k in ordered] == [2, 2, 1, 1, 1, 1]
    monkeypatch.setenv("FREE_COMPLIANCE_PROFILE", "full")  # all three force policies freeze there
    assert [k.keys_by_dimension["policy"] for k in longest_first(keys)][-2:] == ["fixed_k", "fixed_k"]
    assert longest_first(["a", "b"]) == ["a", "b"]  # single-dimension keys keep their order


def test_report_names_the_commit_the_command_started_at(tmp_path):
    from pipelines.cli import source_commit, write_report

    art = tmp_path / "artifacts"
    art.mkdir()
    (art / "summary.json").write_text(json.dumps({"policies": {}}))
    (art / "tables.md").write_text("## e1\n")

    class Storage:
        def artifact_path(self, asset, name):
            return art / name

    now = source_commit()
    out = write_report(Storage(), tmp_path / "report", "repro", 60.0, 120.0, commit="0000000")
    s = json.loads((out / "summary.json").read_text())
    assert s["commit"] == "0000000" and s["wall_s"] == 120.0 and s["command_wall_s"] == 60.0
    readme = (out / "README.md").read_text()
    assert "at commit `0000000`" in readme and (out / "tables.md").exists()
    assert (f"the checkout was at `{now}`" in readme) == (now is not None)
    readme = (write_report(Storage(), tmp_path / "report", "repro", 60.0) / "README.md").read_text()
    assert f"at commit `{now}` on" in readme and "the checkout was at" not in readme
    assert "recorded by an earlier command" not in readme
    reused = (write_report(Storage(), tmp_path / "r1", "repro", 60.0, 900.0, sessions_recorded=0) / "README.md").read_text()
    assert "15.0 min wall from the first recording" in reused and "recorded by an earlier command" in reused
    assert not (out / "labels.md").exists() and "labels against" not in readme  # no label validation here
    import pandas as pd

    pd.DataFrame({"axis": ["x", "z"], "n": [4, 4], "label": [128.0, 633.0], "hand": [658.0, 484.0],
                  "series": [381.0, 363.0], "ratio_series": [0.336, 1.74]}).to_parquet(art / "labels_vs_operator.parquet")
    readme = (write_report(Storage(), tmp_path / "report", "repro", 60.0) / "README.md").read_text()
    labels = (tmp_path / "report" / "labels.md").read_text()
    assert "[the labels against the simulated operator](labels.md)" in readme
    assert "| x      |   4 |     128 |    658 |      381 |          0.336 |" in labels
    (art / "summary.json").unlink()
    with pytest.raises(FileNotFoundError, match="summary.json"):
        write_report(Storage(), tmp_path / "r2", "repro", 1.0)
