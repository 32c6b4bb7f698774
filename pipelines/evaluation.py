"""Re-evaluation: a nightly schedule over all five policies, and a sensor for each newly trained checkpoint."""

import dagster as dg

from assets.evaluation import evaluation_tables, policy_rollouts
from assets.learning import policy_seed_partitions, trained_policies

evaluate_policies = dg.define_asset_job(
    "evaluate_policies", selection=[policy_rollouts],
    description="Closed-loop rollouts of one (policy, seed) checkpoint.",
)
refresh_evaluation_tables = dg.define_asset_job(
    "refresh_evaluation_tables", selection=[evaluation_tables],
    description="Rebuild the paper's tables from every materialized rollout partition.",
)


@dg.schedule(cron_schedule="0 2 * * *", job=evaluate_policies, execution_timezone="UTC",
             default_status=dg.DefaultScheduleStatus.STOPPED,
             description="Nightly: re-run the rollouts of every (policy, seed) partition.")
def nightly_policy_evaluation(context: dg.ScheduleEvaluationContext):
    stamp = context.scheduled_execution_time.strftime("%Y-%m-%d")
    for key in policy_seed_partitions.get_partition_keys():
        yield dg.RunRequest(run_key=f"nightly-{stamp}-{key}", partition_key=key, tags={"evaluation": "nightly"})


@dg.asset_sensor(asset_key=trained_policies.key, job=evaluate_policies, minimum_interval_seconds=60,
                 description="Evaluates a checkpoint as soon as its trained_policies partition is materialized.")
def new_checkpoint_evaluation(context: dg.SensorEvaluationContext, asset_event: dg.EventLogEntry):
    materialization = asset_event.asset_materialization
    if materialization is None or materialization.partition is None:
        return dg.SkipReason("trained_policies materialization without a partition")
    return dg.RunRequest(run_key=f"checkpoint-{materialization.partition}-{asset_event.timestamp}",
                         partition_key=materialization.partition,
                         tags={"evaluation": "new-checkpoint"})


@dg.run_status_sensor(run_status=dg.DagsterRunStatus.SUCCESS, monitored_jobs=[evaluate_policies],
                      request_job=refresh_evaluation_tables, minimum_interval_seconds=60,
                      description="Rebuilds the evaluation tables after rollouts finish.")
def tables_after_rollouts(context: dg.RunStatusSensorContext):
    return dg.RunRequest(run_key=f"tables-{context.dagster_run.run_id}")
