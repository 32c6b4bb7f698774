"""The one Definitions object of the project: assets, checks, jobs, schedules, sensors, resources."""


import dagster as dg

from assets import identification, learning, recording, validation
from assets.learning import TrainingConfig
from pipelines.campaign import campaign_recording_sensor, register_campaign
from resources.rig import rig_resource_from_env
from resources.storage import ProjectStorage, StorageIOManager, default_data_dir


def build_definitions(data_dir: str | None = None, rig=None) -> dg.Definitions:
    """Definitions over a storage base directory (``$FREE_COMPLIANCE_DATA`` or ``./data``) and a rig."""
    base = data_dir or default_data_dir()
    return dg.Definitions(
        assets=dg.load_assets_from_modules([recording, identification, validation, learning]),
        asset_checks=dg.load_asset_checks_from_modules([recording, identification, validation, learning]),
        jobs=[register_campaign],
        sensors=[campaign_recording_sensor],
        resources={
            "io_manager": StorageIOManager(base_dir=base),
            "storage": ProjectStorage(base_dir=base),
            "rig": rig if rig is not None else rig_resource_from_env(),
            "training": TrainingConfig(),
        },
    )


defs = build_definitions()
