"""Command line entry: ``python -m pipelines.cli demo`` materializes the whole graph at demo scale.

Runs go through the persistent Dagster instance at ``$DAGSTER_HOME`` (default ``data/dagster_home``),
so every run, materialization and figure is visible afterwards in ``dagster dev -w workspace.yaml``.
"""

import argparse
import os
import sys
import time
from pathlib import Path

from resources.storage import PROJECT_ROOT, default_data_dir


def ensure_dagster_home() -> Path:
    home = Path(os.environ.setdefault("DAGSTER_HOME", str(Path(default_data_dir()) / "dagster_home")))
    home.mkdir(parents=True, exist_ok=True)
    (home / "dagster.yaml").touch(exist_ok=True)
    return home


def _materialized_partitions(instance, asset_key) -> set[str]:
    return set(instance.get_materialized_partitions(asset_key))


def run_demo(plan_name: str, force: bool) -> int:
    home = ensure_dagster_home()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import dagster as dg
    from tqdm import tqdm

    from hardware.campaign import PLANS
    from pipelines.campaign import register_plan
    from pipelines.definitions import defs
    from resources.storage import ProjectStorage

    instance = dg.DagsterInstance.get()
    storage = ProjectStorage(base_dir=default_data_dir())
    plan = PLANS[plan_name]
    ids = register_plan(plan, storage, instance)
    job = defs.resolve_implicit_global_asset_job_def()
    session_key = dg.AssetKey("recorded_session")
    done = set() if force else _materialized_partitions(instance, session_key)
    todo = [i for i in ids if i not in done]
    print(f"campaign '{plan_name}': {len(ids)} sessions, {len(todo)} to record "
          f"(rig: {os.environ.get('FREE_COMPLIANCE_RIG', 'mujoco')})", flush=True)
    started = time.perf_counter()
    for sid in tqdm(todo, desc="recording sessions", unit="session"):
        result = job.execute_in_process(instance=instance, partition_key=sid,
                                        asset_selection=[session_key], raise_on_error=False)
        if not result.success:
            print(f"recording {sid} failed; see `dagster dev -w workspace.yaml` (run {result.run_id})",
                  file=sys.stderr)
            return 1
    downstream = [k for k in job.asset_layer.executable_asset_keys if k != session_key]
    if downstream:
        print(f"materializing {len(downstream)} downstream assets ...", flush=True)
        result = job.execute_in_process(instance=instance, asset_selection=downstream, raise_on_error=False)
        if not result.success:
            print(f"downstream run {result.run_id} failed", file=sys.stderr)
            return 1
    print(f"\ndone in {time.perf_counter() - started:.0f} s")
    print(f"  recordings (MCAP, open in Foxglove): {storage.root / 'sessions'}")
    print(f"  figures and tables:                  {storage.root / 'artifacts'}")
    print(f"  Dagster instance:                    {home}")
    print(f"  browse runs and assets:              .venv/bin/dagster dev -w {PROJECT_ROOT / 'workspace.yaml'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.cli", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="record a campaign and materialize every asset")
    demo.add_argument("--plan", default="demo", choices=["demo", "full"])
    demo.add_argument("--force", action="store_true", help="re-record sessions already recorded")
    args = parser.parse_args(argv)
    if args.command == "demo":
        return run_demo(args.plan, args.force)
    return 2


if __name__ == "__main__":
    sys.exit(main())
