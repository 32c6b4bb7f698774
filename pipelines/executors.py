"""Executors chosen by configuration, and the launcher that runs many partitions at once.

Dagster runs one partition per run; an executor decides where the steps of a run execute. The
project's Definitions take their executor from the environment (configuration, not code):

``FREE_COMPLIANCE_EXECUTOR``
    ``multiprocess`` (default): each step in a child process on this machine;
    ``in_process``: everything in the launching process (debugging);
    ``dask``: steps on a Dask cluster through ``dagster-dask`` (see ``FREE_COMPLIANCE_DASK``).
``FREE_COMPLIANCE_CONCURRENCY``
    partitions (runs) at once in :func:`run_partitions`, and steps at once inside one run of the
    multiprocess executor; default: the number of cores.
``FREE_COMPLIANCE_DASK``
    ``local`` (default; a ``distributed.LocalCluster`` per run), the address of an existing
    scheduler (``tcp://host:8786``), or ``slurm`` (``dask_jobqueue.SLURMCluster``; its keyword
    arguments as a JSON object in ``FREE_COMPLIANCE_SLURM``, e.g.
    ``{"cores": 8, "memory": "32GB", "queue": "gpu", "job_extra_directives": ["--gres=gpu:1"]}``).

Steps that need a GPU carry the Dask resource requirement ``GPU=1`` (``resources.compute.GPU_STEP_TAGS``):
on a Dask cluster they run only on workers started with ``--resources GPU=1`` and, when no worker
declares one, wait (the run's event log says so) instead of running on a CPU.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import signal
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import dagster as dg
from dagster_dask.executor import DaskExecutor, get_dask_resource_requirements
from distributed.diagnostics.plugin import WorkerPlugin

from resources.compute import default_concurrency

EXECUTOR_ENV = "FREE_COMPLIANCE_EXECUTOR"
DASK_ENV = "FREE_COMPLIANCE_DASK"
SLURM_ENV = "FREE_COMPLIANCE_SLURM"
EXECUTOR_KINDS = ("multiprocess", "in_process", "dask")
FORKSERVER_PRELOAD = ("pipelines.definitions",)


def dask_cluster_config(spec: str | None = None) -> dict:
    """The ``cluster`` field of dagster-dask's executor config for ``FREE_COMPLIANCE_DASK``-style ``spec``."""
    spec = os.environ.get(DASK_ENV, "local") if spec is None else spec
    if spec == "local":
        return {"local": {"n_workers": default_concurrency(), "threads_per_worker": 1}}
    if spec.startswith(("tcp://", "tls://", "ws://", "wss://", "inproc://")):
        return {"existing": {"address": spec}}
    if spec == "slurm":
        raw = os.environ.get(SLURM_ENV, "{}")
        try:
            kwargs = json.loads(raw)
        except json.JSONDecodeError as err:
            raise ValueError(f"{SLURM_ENV}: expected a JSON object of SLURMCluster arguments, found {raw!r} ({err})") from None
        if not isinstance(kwargs, dict):
            raise ValueError(f"{SLURM_ENV}: expected a JSON object of SLURMCluster arguments, found {raw!r}")
        # SLURMCluster starts no job unless asked: one worker job unless the arguments say otherwise
        kwargs.setdefault("n_workers", 1)
        return {"slurm": kwargs}
    raise ValueError(f"{DASK_ENV}: expected 'local', 'slurm' or a scheduler address (tcp://host:8786), found {spec!r}")


class WaitingDaskExecutor(DaskExecutor):
    """dagster-dask's executor with two changes: it first says which steps no worker can take
    (resource requirements such as ``GPU=1``; Dask holds those steps until such a worker joins), and
    it hands each step's arguments to Dask as one pickled payload. Dask walks the arguments of a
    task looking for futures, and this Dagster's records (a partition subset in the known state of
    a partitioned run) refuse iteration, so dagster-dask's own submission fails on partitioned runs.
    """

    def execute(self, plan_context, execution_plan):
        import dask.distributed

        needs = {
            step.key: req
            for level in execution_plan.get_steps_to_execute_by_level()
            for step in level
            if (req := get_dask_resource_requirements(step.tags))
        }
        if needs and self.cluster_type == "existing":
            for line in unmet_requirements(self.cluster_configuration["address"], needs):
                plan_context.log.warning(line)
        cluster = self._cluster(plan_context.job_name)
        instance_ref = plan_context.instance.get_ref()
        with dask.distributed.Client(cluster) as client:
            client.register_plugin(DefaultTermination(), name=DefaultTermination.name)
            futures = {}
            for level in execution_plan.get_steps_to_execute_by_level():
                for step in level:
                    deps = [futures[k] for step_input in step.step_inputs for k in step_input.dependency_keys]
                    payload = pickle.dumps((plan_context.reconstructable_job, plan_context.dagster_run,
                                            plan_context.run_config, [step.key], instance_ref,
                                            execution_plan.known_state))
                    futures[step.key] = client.submit(
                        _step_on_worker, deps, payload, key=f"{plan_context.job_name}.{step.key}.{plan_context.run_id}",
                        resources=get_dask_resource_requirements(step.tags), pure=False,
                    )
            for _, events in dask.distributed.as_completed(list(futures.values()), with_results=True):
                yield from pickle.loads(events)

    def _cluster(self, job_name: str):
        if self.cluster_type == "existing":
            return self.cluster_configuration["address"]
        if self.cluster_type == "local":
            from distributed import LocalCluster

            return LocalCluster(**self.build_dict(job_name))
        if self.cluster_type == "slurm":
            from dask_jobqueue import SLURMCluster

            return SLURMCluster(**self.build_dict(job_name))
        raise ValueError(f"dask executor: cluster type {self.cluster_type!r}: expected 'existing', 'local' or 'slurm'")


class DefaultTermination(WorkerPlugin):
    """Dask worker plugin: a worker whose SIGTERM is ignored gets the default disposition back.

    Dagster maps SIGTERM onto SIGINT's handler in the process that runs a job; a process started in
    the background from a shell (``nohup``, ``&``, CI) has SIGINT ignored, so SIGTERM ends up
    ignored too, and the workers a LocalCluster spawns from there inherit that. Every subprocess a
    step starts inherits it in turn: Dagster's compute-log ``tail -F`` then outlives its
    ``terminate()``, and each step ends with two 30 s timeouts (and leaves the tail behind).
    """

    name = "free-compliance-default-termination"

    def setup(self, worker=None) -> None:
        if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) == signal.SIG_IGN:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _step_on_worker(dependencies, payload: bytes):
    """Run one step on a Dask worker (``dependencies`` only order the tasks); returns its events,
    pickled (Dask would otherwise walk the event records to size them)."""
    from dagster_dask.executor import query_on_dask_worker

    return pickle.dumps(query_on_dask_worker(dependencies, *pickle.loads(payload)))


def unmet_requirements(address: str, needs: dict[str, dict]) -> list[str]:
    """One message per step whose Dask resource requirement no worker of the scheduler at ``address`` meets."""
    from distributed import Client

    with Client(address, timeout=30) as client:
        workers = client.scheduler_info(n_workers=-1)["workers"]
    offered = [w.get("resources", {}) for w in workers.values()]
    out = []
    for key, req in sorted(needs.items()):
        if not any(all(res.get(r, 0) >= n for r, n in req.items()) for res in offered):
            want = " ".join(f"{r}={n}" for r, n in req.items())
            out.append(
                f"step {key} needs a Dask worker with resources {want}; none of the {len(workers)} workers at "
                f"{address} declares it, so the step waits until one joins "
                f"(start one with `dask worker {address} --resources {want}`)"
            )
    return out


@dg.executor(
    name="dask",
    config_schema={"cluster": dg.Field(dg.Permissive(), description="dagster-dask's cluster config")},
    requirements=dg.multiple_process_executor_requirements(),
)
def waiting_dask_executor(init_context):
    """dagster-dask's executor (same ``cluster`` config) with the unmet-requirement warning."""
    ((cluster_type, cluster_configuration),) = init_context.executor_config["cluster"].items()
    return WaitingDaskExecutor(cluster_type, cluster_configuration)


def executor_from_env() -> dg.ExecutorDefinition:
    """The executor ``FREE_COMPLIANCE_EXECUTOR`` names (module docstring), configured."""
    kind = os.environ.get(EXECUTOR_ENV, "multiprocess")
    if kind == "multiprocess":
        # Children fork from a server that has imported the code location once: a spawned child
        # would import torch, lerobot and mujoco again for every step (seconds each).
        return dg.multiprocess_executor.configured({
            "max_concurrent": default_concurrency(),
            "start_method": {"forkserver": {"preload_modules": list(FORKSERVER_PRELOAD)}},
        })
    if kind == "in_process":
        return dg.in_process_executor
    if kind == "dask":
        return waiting_dask_executor.configured({"cluster": dask_cluster_config()})
    raise ValueError(f"{EXECUTOR_ENV}: expected one of {EXECUTOR_KINDS}, found {kind!r}")


# -- many partitions at once ---------------------------------------------------------------------
@dataclass
class PartitionRun:
    """Outcome of one partition's run."""

    partition_key: str | None
    run_id: str
    success: bool
    errors: list[str] = field(default_factory=list)


def asset_job_pointer():
    """The implicit asset job of ``pipelines.definitions.defs``, as a pointer that child processes and
    Dask workers load by import (their environment then selects the rig, storage and executor)."""
    from dagster._core.definitions.reconstruct import ReconstructableRepository

    from resources.storage import PROJECT_ROOT

    repo = ReconstructableRepository.for_module("pipelines.definitions", "defs", working_directory=str(PROJECT_ROOT))
    return repo.get_reconstructable_job("__ASSET_JOB")


def _start_forkserver() -> None:
    """Start the multiprocess executor's fork server from this (main) thread: started lazily by
    runs launched from several threads at once, it hangs them."""
    import multiprocessing
    import multiprocessing.forkserver

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["dagster._core.executor.multiprocess", *FORKSERVER_PRELOAD])
    multiprocessing.forkserver.ensure_running()


def run_partitions(
    asset_keys: Sequence[dg.AssetKey],
    partition_keys: Sequence[str | dg.MultiPartitionKey | None],
    instance: dg.DagsterInstance,
    *,
    max_concurrent: int | None = None,
    run_config: dict | None = None,
    on_done: Callable[[PartitionRun], None] | None = None,
) -> list[PartitionRun]:
    """Materialize ``asset_keys`` for each partition key, one Dagster run per key, at most
    ``max_concurrent`` runs at once (default :func:`default_concurrency`); results in key order.

    Each run uses the executor of :func:`executor_from_env` (its steps in child processes, or on
    Dask workers), so this process only orchestrates. ``on_done`` is called as runs finish.
    """
    recon = asset_job_pointer()
    recon.get_definition()  # import the code location here: imports racing in the run threads can hang
    if os.environ.get(EXECUTOR_ENV, "multiprocess") == "multiprocess":
        _start_forkserver()
    lock = threading.Lock()

    def one(key: str | None) -> PartitionRun:
        tags = None
        if key is not None:
            tags = {"dagster/partition": str(key)}
            for dim, value in getattr(key, "keys_by_dimension", {}).items():  # a MultiPartitionKey
                tags[f"dagster/partition/{dim}"] = value
        with dg.execute_job(recon, instance=instance, asset_selection=list(asset_keys), tags=tags,
                            run_config=run_config, raise_on_error=False) as result:
            # The user-code error of each failed step (Dagster wraps it as the cause).
            errors = [(ev.event_specific_data.error.cause or ev.event_specific_data.error).message.strip()
                      for ev in result.all_events if ev.is_step_failure]
            if not result.success and not errors:  # the run failed outside any step (executor, config)
                for ev in instance.all_logs(result.run_id):
                    info = ev.dagster_event and getattr(ev.dagster_event.event_specific_data, "error", None)
                    if ev.dagster_event and (ev.dagster_event.is_run_failure or info):
                        errors.append(ev.message + (f"\n{info.message.strip()}" if info else ""))
            out = PartitionRun(key, result.run_id, result.success, errors)
        if on_done is not None:
            with lock:
                on_done(out)
        return out

    n = max_concurrent or default_concurrency()
    with shared_log_handlers(instance):
        if n == 1 or len(partition_keys) <= 1:
            return [one(k) for k in partition_keys]
        with ThreadPoolExecutor(max_workers=n, thread_name_prefix="partition-run") as pool:
            return list(pool.map(one, partition_keys))


_handlers_lock = threading.Lock()
_handlers_users: dict[int, int] = {}


@contextlib.contextmanager
def shared_log_handlers(instance: dg.DagsterInstance):
    """While open (re-entrant, from any thread), every run on ``instance`` gets the same YAML log
    handlers. Each run builds its log manager with them through logging.config.dictConfig, which
    takes every handler's lock: beside another run's logging that deadlocks."""
    with _handlers_lock:
        users = _handlers_users.get(id(instance), 0)
        if users == 0:
            handlers = list(instance.get_yaml_python_handlers())
            instance.get_yaml_python_handlers = lambda: handlers
        _handlers_users[id(instance)] = users + 1
    try:
        yield
    finally:
        with _handlers_lock:
            _handlers_users[id(instance)] -= 1
            if _handlers_users[id(instance)] == 0:
                del _handlers_users[id(instance)]
                del instance.get_yaml_python_handlers
