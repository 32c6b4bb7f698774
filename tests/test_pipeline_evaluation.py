"""Schedules and sensors of the evaluation, with Dagster's test utilities."""

import datetime

import dagster as dg

from assets.learning import POLICIES, policy_seed_partitions, trained_policies
from pipelines.definitions import defs
from pipelines.evaluation import new_checkpoint_evaluation, nightly_policy_evaluation, tables_after_rollouts


def test_nightly_schedule_requests_every_policy_and_seed():
    ctx = dg.build_schedule_context(scheduled_execution_time=datetime.datetime(2026, 12, 12, 2, 0))
    requests = list(nightly_policy_evaluation(ctx))
    keys = [r.partition_key for r in requests]
    assert sorted(keys) == sorted(policy_seed_partitions.get_partition_keys())
    assert {k.keys_by_dimension["policy"] for k in keys} == set(POLICIES)
    assert len({r.run_key for r in requests}) == len(requests)
    assert all(r.run_key.startswith("nightly-2026-12-12-") for r in requests)


def test_new_checkpoint_sensor_evaluates_exactly_that_checkpoint_once():
    with dg.instance_for_test() as instance:
        key = dg.MultiPartitionKey({"policy": "ours", "seed": "0"})
        instance.report_runless_asset_event(dg.AssetMaterialization(asset_key=trained_policies.key, partition=key))
        tick = new_checkpoint_evaluation.evaluate_tick(dg.build_sensor_context(instance=instance, definitions=defs))
        assert [r.partition_key for r in tick.run_requests] == [key]
        again = new_checkpoint_evaluation.evaluate_tick(
            dg.build_sensor_context(instance=instance, definitions=defs, cursor=tick.cursor))
        assert again.run_requests == []


def test_tables_refresh_after_a_successful_evaluation_run():
    with dg.instance_for_test() as instance:
        run = instance.create_run_for_job(defs.resolve_job_def("evaluate_policies"))
        event = dg.DagsterEvent(event_type_value="PIPELINE_SUCCESS", job_name=run.job_name)
        ctx = dg.build_run_status_sensor_context(sensor_name=tables_after_rollouts.name, dagster_instance=instance,
                                                 dagster_run=run, dagster_event=event)
        assert tables_after_rollouts(ctx).run_key == f"tables-{run.run_id}"


def test_evaluation_assets_and_schedule_are_defined():
    graph = defs.resolve_asset_graph()
    for name in ("controller_validation", "policy_rollouts", "evaluation_tables", "trained_policies"):
        assert graph.has(dg.AssetKey(name)), name
    assert {s.name for s in defs.schedules} == {"nightly_policy_evaluation"}
