"""Executors by configuration, and partitions run side by side: the results do not depend on where
the steps ran (in process, child processes, Dask workers)."""

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import dagster as dg
import pytest

from hardware.campaign import CampaignPlan
from pipelines.campaign import register_plan
from pipelines.executors import dask_cluster_config, executor_from_env, unmet_requirements
from resources.compute import DASK_RESOURCE_REQUIREMENTS_KEY, default_concurrency, gpu_step_tags, torch_threads_per_step
from resources.storage import PROJECT_ROOT, ProjectStorage

QUIET = {"loggers": {"console": {"config": {"log_level": "ERROR"}}}}
UP_TO_LABELS = [
    (["recorded_session"], "sessions"),
    (["payload_calibration", "wrench_dynamics", "rff_bias_model", "free_space_noise_floor"], None),
    (["session_wrench_bias", "estimated_wrench"], "demos"),
    (["contact_frames"], None),
    (["compliance_labels"], "demos"),
]
# Smallest campaign the label chain accepts: a calibration, fast and slow sweeps (one of each held
# out for the noise floor) and two demonstrations.
PLAN = CampaignPlan(sweeps_per_speed=2, held_out_sweeps_per_speed=1, sweep_duration_s=4.0, operators=("op0",),
                    episodes_per_cell=1, demonstration_duration_s=12.0, cameras=False)


def test_executor_kinds_by_configuration(monkeypatch):
    monkeypatch.setenv("FREE_COMPLIANCE_CONCURRENCY", "3")
    monkeypatch.delenv("FREE_COMPLIANCE_EXECUTOR", raising=False)
    mp = executor_from_env()
    assert mp.name == "multiprocess"
    monkeypatch.setenv("FREE_COMPLIANCE_EXECUTOR", "in_process")
    assert executor_from_env().name == "in_process"
    monkeypatch.setenv("FREE_COMPLIANCE_EXECUTOR", "dask")
    monkeypatch.setenv("FREE_COMPLIANCE_DASK", "tcp://10.0.0.5:8786")
    dask = executor_from_env()
    assert dask.name == "dask"
    assert dask_cluster_config() == {"existing": {"address": "tcp://10.0.0.5:8786"}}
    monkeypatch.setenv("FREE_COMPLIANCE_EXECUTOR", "ray")
    with pytest.raises(ValueError, match="FREE_COMPLIANCE_EXECUTOR: expected one of .* found 'ray'"):
        executor_from_env()


def test_dask_cluster_settings(monkeypatch):
    monkeypatch.setenv("FREE_COMPLIANCE_CONCURRENCY", "2")
    assert dask_cluster_config("local") == {"local": {"n_workers": 2, "threads_per_worker": 1}}
    monkeypatch.setenv("FREE_COMPLIANCE_SLURM", '{"cores": 8, "memory": "32GB", "job_extra_directives": ["--gres=gpu:1"]}')
    assert dask_cluster_config("slurm") == {"slurm": {"cores": 8, "memory": "32GB", "job_extra_directives": ["--gres=gpu:1"],
                                                      "n_workers": 1}}
    monkeypatch.setenv("FREE_COMPLIANCE_SLURM", '{"n_workers": 4}')
    assert dask_cluster_config("slurm") == {"slurm": {"n_workers": 4}}
    monkeypatch.setenv("FREE_COMPLIANCE_SLURM", "cores=8")
    with pytest.raises(ValueError, match="FREE_COMPLIANCE_SLURM: expected a JSON object"):
        dask_cluster_config("slurm")
    with pytest.raises(ValueError, match="FREE_COMPLIANCE_DASK: expected 'local', 'slurm' or a scheduler address"):
        dask_cluster_config("host:8786")


def test_concurrency_and_torch_threads(monkeypatch):
    monkeypatch.setenv("FREE_COMPLIANCE_CONCURRENCY", "0")
    with pytest.raises(ValueError, match="FREE_COMPLIANCE_CONCURRENCY: expected a positive integer, found '0'"):
        default_concurrency()
    monkeypatch.setenv("FREE_COMPLIANCE_CONCURRENCY", str(os.cpu_count() or 1))
    assert torch_threads_per_step() == 1  # as many steps as cores: one thread each
    monkeypatch.setenv("FREE_COMPLIANCE_CONCURRENCY", "1")
    assert torch_threads_per_step() == (os.cpu_count() or 1)


def test_gpu_steps_carry_the_dask_requirement(monkeypatch):
    from dagster_dask.executor import DASK_RESOURCE_REQUIREMENTS_KEY as KEY

    from pipelines.definitions import defs

    assert DASK_RESOURCE_REQUIREMENTS_KEY == KEY
    node = defs.resolve_asset_graph().get(dg.AssetKey("trained_policies"))
    assert json.loads(node.assets_def.op.tags[KEY]) == {"GPU": 1}
    monkeypatch.setenv("FREE_COMPLIANCE_GPU_STEPS", "cpu")
    assert gpu_step_tags() == {}
    monkeypatch.setenv("FREE_COMPLIANCE_GPU_STEPS", "yes")
    with pytest.raises(ValueError, match="FREE_COMPLIANCE_GPU_STEPS: expected 'gpu' or 'cpu', found 'yes'"):
        gpu_step_tags()


def _stage_keys(ids: list[str], which: str | None) -> list[str | None]:
    if which is None:
        return [None]
    return ids if which == "sessions" else [i for i in ids if i.startswith("demo-")]


def _results(data: Path, ids: list[str]) -> tuple[dict, dict]:
    storage = ProjectStorage(base_dir=str(data))
    recordings = {sid: Path(storage.session_path(sid).path).read_bytes() for sid in ids}
    labels = {}
    for sid in ids:
        if sid.startswith("demo-"):
            with open(data / "assets" / "compliance_labels" / f"{sid}.pkl", "rb") as fh:
                labels[sid] = pickle.load(fh)
    return recordings, labels


def _assert_same(a, b, path: str, rtol: float = 0.0) -> None:
    """Equality of nested label values (arrays: NaN equal to NaN, within ``rtol``), mappings, sequences, objects."""
    import dataclasses

    import numpy as np

    if isinstance(a, np.ndarray):
        if rtol and a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=rtol, atol=0.0, err_msg=path)
        else:
            np.testing.assert_array_equal(a, b, err_msg=path)
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _assert_same(a[k], b[k], f"{path}.{k}", rtol)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{path}[{i}]", rtol)
    elif dataclasses.is_dataclass(a) or hasattr(a, "__dict__"):
        assert type(a) is type(b), path
        fields = [f.name for f in dataclasses.fields(a)] if dataclasses.is_dataclass(a) else list(vars(a))
        for name in fields:
            _assert_same(getattr(a, name), getattr(b, name), f"{path}.{name}", rtol)
    elif isinstance(a, float) and a != a:
        assert b != b, path
    elif isinstance(a, float) and rtol:
        assert abs(a - b) <= rtol * abs(b), path
    else:
        assert a == b, path


def _assert_labels_equal(a, b, rtol: float = 0.0):
    assert a.keys() == b.keys()
    for sid in a:
        _assert_same(a[sid], b[sid], sid, rtol)


@pytest.fixture(scope="module")
def in_process_reference(tmp_path_factory):
    """The small campaign up to its labels, in process one partition at a time: (ids, recordings, labels)."""
    from pipelines.definitions import build_definitions
    from resources.rig import MujocoRigResource

    ref = tmp_path_factory.mktemp("in_process")
    job = build_definitions(str(ref), rig=MujocoRigResource()).resolve_implicit_global_asset_job_def()
    with dg.instance_for_test() as instance:
        ids = register_plan(PLAN, ProjectStorage(base_dir=str(ref)), instance)
        for names, which in UP_TO_LABELS:
            for key in _stage_keys(ids, which):
                assert job.execute_in_process(instance=instance, partition_key=key, run_config=QUIET,
                                              asset_selection=[dg.AssetKey(n) for n in names]).success, (names, key)
    return (ids, *_results(ref, ids))


@pytest.mark.slow
def test_multiprocess_partitions_give_the_in_process_results(tmp_path, monkeypatch, in_process_reference):
    """The same partitions, in process one by one and side by side in child processes: byte-identical
    recordings and equal labels."""
    from pipelines.executors import run_partitions

    ids, rec_ref, lab_ref = in_process_reference
    # Multiprocess executor, two partitions at once; children build their Definitions from the environment.
    data = tmp_path / "multiprocess"
    monkeypatch.setenv("FREE_COMPLIANCE_DATA", str(data))
    monkeypatch.setenv("FREE_COMPLIANCE_RIG", "mujoco")
    monkeypatch.setenv("FREE_COMPLIANCE_EXECUTOR", "multiprocess")
    with dg.instance_for_test() as instance:
        assert register_plan(PLAN, ProjectStorage(base_dir=str(data)), instance) == ids
        for names, which in UP_TO_LABELS:
            runs = run_partitions([dg.AssetKey(n) for n in names], _stage_keys(ids, which), instance,
                                  max_concurrent=2, run_config=QUIET)
            assert all(r.success for r in runs), [(r.partition_key, r.errors) for r in runs]
            pids = {ev.dagster_event.pid for r in runs for ev in instance.all_logs(r.run_id) if ev.dagster_event
                    and ev.dagster_event.is_step_start}
            assert os.getpid() not in pids  # the steps ran in child processes
    rec, lab = _results(data, ids)
    assert rec.keys() == rec_ref.keys()
    for sid in ids:
        assert rec[sid] == rec_ref[sid], f"{sid}: recording differs between executors"
    _assert_labels_equal(lab, lab_ref)


DASK_DRIVER = textwrap.dedent("""
    import json, os, sys
    import dagster as dg
    from pipelines.executors import run_partitions

    def main():
        stages, home = json.loads(sys.argv[1]), sys.argv[2]
        out = []
        with dg.DagsterInstance.from_config(home) as instance:
            for names, keys in stages:
                runs = run_partitions([dg.AssetKey(n) for n in names], keys, instance, max_concurrent=2)
                for r in runs:
                    pids = sorted({ev.dagster_event.pid for ev in instance.all_logs(r.run_id)
                                   if ev.dagster_event and ev.dagster_event.is_step_start})
                    out.append({"key": r.partition_key, "names": names, "success": r.success, "errors": r.errors,
                                "pids": pids, "run_id": r.run_id})
        print("RESULT " + json.dumps(out))

    if __name__ == "__main__":
        main()
""")


def _dask_env(data: Path, address: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FREE_COMPLIANCE_")}
    env.update(FREE_COMPLIANCE_DATA=str(data), FREE_COMPLIANCE_RIG="mujoco", FREE_COMPLIANCE_EXECUTOR="dask",
               FREE_COMPLIANCE_DASK=address, HF_HUB_OFFLINE="1", MUJOCO_GL="egl",
               PYTHONPATH=str(PROJECT_ROOT) + os.pathsep + env.get("PYTHONPATH", ""))
    return env


def _drive(tmp_path: Path, data: Path, address: str, stages: list, timeout: float, extra_env: dict | None = None):
    home = tmp_path / "dagster_home"
    home.mkdir(exist_ok=True)
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    driver = tmp_path / "drive.py"
    driver.write_text(DASK_DRIVER)
    env = _dask_env(data, address) | (extra_env or {})
    return subprocess.Popen([sys.executable, str(driver), json.dumps(stages), str(home)], cwd=PROJECT_ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc, timeout: float) -> list[dict]:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-4000:]
    line = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
    assert line, err[-4000:]
    return json.loads(line[-1][len("RESULT "):])


def _one_demonstration(data: Path, home: Path, duration_s: float) -> tuple[ProjectStorage, str]:
    """A Dagster home and storage under which one camera-less demonstration is registered."""
    home.mkdir()
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    plan = CampaignPlan(calibration_sessions=0, sweeps_per_speed=0, held_out_sweeps_per_speed=0, operators=("op0",),
                        demonstration_duration_s=duration_s, cameras=False)
    storage = ProjectStorage(base_dir=str(data))
    with dg.DagsterInstance.from_config(str(home)) as instance:
        sid = register_plan(plan, storage, instance)[0]
    return storage, sid


@pytest.fixture()
def dask_cluster(tmp_path, monkeypatch):
    """Two worker processes on loopback, started with the configuration a cluster's workers would
    have (storage under ``tmp_path / "dask"``, the MuJoCo rig)."""
    from distributed import Client, LocalCluster

    for k, v in _dask_env(tmp_path / "dask", "").items():
        if k.startswith("FREE_COMPLIANCE_") and k != "FREE_COMPLIANCE_DASK":
            monkeypatch.setenv(k, v)
    (tmp_path / "worker_tmp").mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp_path / "worker_tmp"))  # where the workers' recordings are written first
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        yield cluster, client


@pytest.mark.slow
@pytest.mark.timeout(2700)  # beyond the driver's 2400 s; inside the full suite on 2 cores it took 15-20 min
def test_campaign_on_a_dask_cluster_matches_in_process(tmp_path, dask_cluster, in_process_reference):
    """A calibration, sweeps and two demonstrations with their labels, through dagster-dask on a
    two-worker LocalCluster: the partitions spread over both workers and the results equal in-process ones."""
    cluster, client = dask_cluster
    worker_pids = client.run(os.getpid)  # address -> pid
    data = tmp_path / "dask"
    home = tmp_path / "dagster_home"
    home.mkdir()
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    ids, rec_ref, lab_ref = in_process_reference
    with dg.DagsterInstance.from_config(str(home)) as instance:
        assert register_plan(PLAN, ProjectStorage(base_dir=str(data)), instance) == ids
    stages = [[names, _stage_keys(ids, which)] for names, which in UP_TO_LABELS]
    results = _finish(_drive(tmp_path, data, cluster.scheduler_address, stages, 2400), 2400)
    assert all(r["success"] for r in results), [(r["key"], r["errors"]) for r in results if not r["success"]]
    by_worker: dict[str, list] = {}
    pid_to_worker = {pid: addr for addr, pid in worker_pids.items()}
    for r in results:
        for pid in r["pids"]:
            by_worker.setdefault(pid_to_worker.get(pid, f"pid {pid}"), []).append(f"{'+'.join(r['names'])}[{r['key']}]")
    (tmp_path / "steps_by_worker.json").write_text(json.dumps(by_worker, indent=1))
    print("steps by Dask worker:", json.dumps(by_worker, indent=1))
    assert set(by_worker) == set(worker_pids), by_worker  # both workers took steps, nothing ran elsewhere

    rec, lab = _results(data, ids)
    for sid in ids:
        assert rec[sid] == rec_ref[sid], f"{sid}: recording differs between Dask and in-process"
    # Dask's nanny starts workers with OMP/MKL/OPENBLAS_NUM_THREADS=1 (distributed.nanny.pre-spawn-environ):
    # BLAS sums in another order than this process, so labels agree to rounding (measured: 4e-15 relative).
    _assert_labels_equal(lab, lab_ref, rtol=1e-12)


def test_unmet_gpu_requirement_is_named(dask_cluster):
    cluster, _ = dask_cluster
    lines = unmet_requirements(cluster.scheduler_address, {"trained_policies": {"GPU": 1}, "recorded_session": {}})
    assert len(lines) == 1 and "step trained_policies needs a Dask worker with resources GPU=1" in lines[0]
    assert "none of the 2 workers" in lines[0] and "--resources GPU=1" in lines[0]


def test_gpu_step_waits_on_cpu_only_workers(dask_cluster):
    """What dagster-dask submits for a GPU step (``resources={"GPU": 1}``) is held by the scheduler,
    not run on a CPU worker, until a worker declaring a GPU joins."""
    import time

    cluster, client = dask_cluster
    fut = client.submit(os.getpid, resources={"GPU": 1}, key="trained_policies-probe", pure=False)
    time.sleep(2.0)
    assert fut.status == "pending"
    states = client.run_on_scheduler(lambda dask_scheduler: {k: t.state for k, t in dask_scheduler.tasks.items()})
    assert states["trained_policies-probe"] == "no-worker"
    fut.cancel()


@pytest.mark.slow
def test_worker_killed_mid_recording_retries_on_the_other(tmp_path, dask_cluster):
    """SIGKILL the worker recording a session: Dask reruns the step on the other worker; the recording
    at its storage path is absent until the rerun publishes a complete one."""
    import signal
    import time

    from hardware.recording import read_session

    cluster, client = dask_cluster
    worker_pids = client.run(os.getpid)
    data = tmp_path / "dask"
    home = tmp_path / "dagster_home"
    storage, sid = _one_demonstration(data, home, 30.0)
    dest = Path(storage.session_path(sid).path)
    proc = _drive(tmp_path, data, cluster.scheduler_address, [[["recorded_session"], [sid]]], 900)
    # Kill the worker once its recording is under way: a .partial MCAP of some size in its temp dir.
    partial = []
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        partial = [p for p in (tmp_path / "worker_tmp").rglob("*.mcap.partial") if p.stat().st_size > 200_000]
        if partial:
            break
        time.sleep(0.05)
    if not partial:
        pytest.fail(f"no recording started: {_finish(proc, 60) if proc.poll() is not None else 'timed out'}")
    with dg.DagsterInstance.from_config(str(home)) as instance:
        (run,) = instance.get_runs()
        victim = next(ev.dagster_event.pid for ev in instance.all_logs(run.run_id)
                      if ev.dagster_event and ev.dagster_event.is_step_start)
    assert victim in worker_pids.values(), (victim, worker_pids)
    os.kill(victim, signal.SIGKILL)
    assert not dest.exists()  # nothing half-written where readers look
    results = _finish(proc, 900)
    assert results[0]["success"], results[0]["errors"]
    survivor = [pid for pid in worker_pids.values() if pid != victim]
    assert results[0]["pids"] == sorted([victim, *survivor]), (results[0]["pids"], worker_pids)
    rec = read_session(dest)
    assert rec.complete and rec.n_samples > 25000
    leftovers = [p.name for p in dest.parent.iterdir() if p.name != dest.name]
    assert not leftovers, leftovers
    print(f"worker pid {victim} killed mid-recording; the step reran on pid {survivor[0]}; recording complete")


# SLURM's two commands as dask-jobqueue calls them, run on this machine: ``sbatch script`` starts the
# job script in its own process group (with SLURM_JOB_ID, the environment exported as SLURM's default
# --export=ALL does) and prints SLURM's reply; ``scancel id`` ends that group.
SBATCH_SHIM = """#!/usr/bin/env bash
set -eu
id=$(( 1000 + $(find "$SLURM_SHIM_DIR" -name '*.sh' | wc -l) ))
cp "$1" "$SLURM_SHIM_DIR/$id.sh"
SLURM_JOB_ID=$id setsid bash "$SLURM_SHIM_DIR/$id.sh" > "$SLURM_SHIM_DIR/slurm-$id.out" 2>&1 < /dev/null &
echo $! > "$SLURM_SHIM_DIR/$id.pid"
echo "Submitted batch job $id"
"""
SCANCEL_SHIM = """#!/usr/bin/env bash
for id in "$@"; do
  echo "$id" >> "$SLURM_SHIM_DIR/cancelled"
  kill -TERM -- -"$(cat "$SLURM_SHIM_DIR/$id.pid")" 2>/dev/null || true
done
"""


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_slurm_configuration_records_on_a_job_started_by_sbatch(tmp_path):
    """``FREE_COMPLIANCE_DASK=slurm``: the executor builds a dask-jobqueue SLURMCluster from
    ``FREE_COMPLIANCE_SLURM``, submits its worker job with ``sbatch`` (a shim that runs the job script
    here), the recording step runs on that job's worker, and the job is cancelled at the end."""
    from hardware.recording import read_session

    shim_bin, jobs = tmp_path / "bin", tmp_path / "jobs"
    shim_bin.mkdir()
    jobs.mkdir()
    for name, text in (("sbatch", SBATCH_SHIM), ("scancel", SCANCEL_SHIM)):
        (shim_bin / name).write_text(text)
        (shim_bin / name).chmod(0o755)
    data = tmp_path / "slurm"
    storage, sid = _one_demonstration(data, tmp_path / "dagster_home", 12.0)
    slurm = {"cores": 1, "processes": 1, "memory": "4GB", "walltime": "00:15:00", "queue": "cpu",
             "job_extra_directives": ["--gres=gpu:0"], "scheduler_options": {"host": "127.0.0.1"},
             "local_directory": str(tmp_path / "worker_scratch")}
    env = {"FREE_COMPLIANCE_SLURM": json.dumps(slurm), "SLURM_SHIM_DIR": str(jobs),
           "PATH": f"{shim_bin}{os.pathsep}{os.environ['PATH']}"}
    proc = _drive(tmp_path, data, "slurm", [[["recorded_session"], [sid]]], 600, extra_env=env)
    results = _finish(proc, 600)
    assert results[0]["success"], results[0]["errors"]
    scripts = sorted(jobs.glob("*.sh"))
    assert len(scripts) == 1, scripts  # one worker job (n_workers defaults to 1)
    script = scripts[0].read_text()
    for directive in ("#SBATCH -p cpu", "#SBATCH --cpus-per-task=1", "#SBATCH --mem=", "#SBATCH -t 00:15:00",
                      "#SBATCH --gres=gpu:0"):
        assert directive in script, (directive, script)
    job = scripts[0].stem
    log = (jobs / f"slurm-{job}.out").read_text()
    assert "Start worker at" in log, log[-2000:]
    assert job in (jobs / "cancelled").read_text().split()  # the cluster cancelled its job on closing
    driver_pid = proc.pid
    assert results[0]["pids"] and driver_pid not in results[0]["pids"]
    rec = read_session(Path(storage.session_path(sid).path))
    assert rec.complete and rec.n_samples > 10000


def _sigterm_probe():
    """(SIGTERM ignored in this process?, seconds a terminated child took to exit; inf if it did not)."""
    import subprocess
    import time

    ignored = int(next(ln for ln in open("/proc/self/status") if ln.startswith("SigIgn")).split()[1], 16)
    child = subprocess.Popen(["sleep", "60"])
    t0 = time.perf_counter()
    child.terminate()
    try:
        child.wait(timeout=3)
        took = time.perf_counter() - t0
    except subprocess.TimeoutExpired:
        child.kill()
        child.wait()
        took = float("inf")
    return bool(ignored & (1 << (signal.SIGTERM - 1))), took


def test_workers_spawned_with_sigterm_ignored_get_it_back():
    """A LocalCluster started where SIGTERM is ignored (Dagster maps SIGTERM onto an ignored SIGINT in
    background shells) spawns workers whose subprocesses cannot be terminated, which made every Dask
    step wait 2 x 30 s for its compute-log tail; the executor's worker plugin restores the default."""
    from distributed import Client, LocalCluster

    from pipelines.executors import DefaultTermination

    previous = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        with LocalCluster(n_workers=1, processes=True, threads_per_worker=1, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            signal.signal(signal.SIGTERM, previous)
            assert client.submit(_sigterm_probe, pure=False).result() == (True, float("inf"))  # the bug, reproduced
            client.register_plugin(DefaultTermination(), name=DefaultTermination.name)
            ignored, took = client.submit(_sigterm_probe, pure=False).result()
            assert not ignored and took < 1.0
    finally:
        signal.signal(signal.SIGTERM, previous)
