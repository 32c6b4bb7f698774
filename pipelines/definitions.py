"""The one Definitions object of the project: assets, checks, jobs, schedules, sensors, resources."""


import dagster as dg

from assets import evaluation, identification, learning, recording, validation
from assets.evaluation import EvaluationConfig
from assets.learning import TrainingConfig
from pipelines.campaign import campaign_recording_sensor, register_campaign
from pipelines.evaluation import (
    evaluate_policies,
    new_checkpoint_evaluation,
    nightly_policy_evaluation,
    refresh_evaluation_tables,
    tables_after_rollouts,
)
from pipelines.executors import executor_from_env
from resources.rig import rig_resource_from_env
from resources.storage import ProjectStorage, StorageIOManager, default_data_dir


def build_definitions(data_dir: str | None = None, rig=None, executor=None) -> dg.Definitions:
    """Definitions over a storage base directory (``$FREE_COMPLIANCE_DATA`` or ``./data``), a rig and an
    executor (default: the one ``$FREE_COMPLIANCE_EXECUTOR`` names, see :mod:`pipelines.executors`)."""
    base = data_dir or default_data_dir()
    return dg.Definitions(
        executor=executor if executor is not None else executor_from_env(),
        assets=dg.load_assets_from_modules([recording, identification, validation, learning, evaluation]),
        asset_checks=dg.load_asset_checks_from_modules([recording, identification, validation, learning, evaluation]),
        jobs=[register_campaign, evaluate_policies, refresh_evaluation_tables],
        schedules=[nightly_policy_evaluation],
        sensors=[campaign_recording_sensor, new_checkpoint_evaluation, tables_after_rollouts],
        resources={
            "io_manager": StorageIOManager(base_dir=base),
            "storage": ProjectStorage(base_dir=base),
            "rig": rig if rig is not None else rig_resource_from_env(),
            "training": TrainingConfig(),
            "evaluation": EvaluationConfig(),
        },
    )


defs = build_definitions()
