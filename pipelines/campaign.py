"""Collection campaigns: register a plan's sessions as partitions, then record them."""


import dataclasses

import dagster as dg

from assets.identification import demonstrations_partitions
from assets.recording import recorded_session, sessions_partitions
from compliance.session import SessionKind
from hardware.campaign import PLANS, CampaignPlan
from resources.storage import ProjectStorage


class CampaignConfig(dg.Config):
    """Which sessions to collect. Unset fields keep the chosen plan's values."""

    plan: str = "demo"
    base_seed: int | None = None
    calibration_sessions: int | None = None
    sweeps_per_speed: int | None = None
    held_out_sweeps_per_speed: int | None = None
    sweep_duration_s: float | None = None
    operators: list[str] | None = None
    episodes_per_cell: int | None = None
    demonstration_duration_s: float | None = None
    cameras: bool | None = None
    camera_hz: float | None = None
    camera_px: int | None = None
    holdbacks_per_s: float | None = None

    def to_plan(self) -> CampaignPlan:
        if self.plan not in PLANS:
            raise dg.Failure(f"campaign plan: expected one of {sorted(PLANS)}, found {self.plan!r}")
        overrides = {f.name: getattr(self, f.name) for f in dataclasses.fields(CampaignPlan)
                     if hasattr(self, f.name) and getattr(self, f.name) is not None}
        if "operators" in overrides:
            overrides["operators"] = tuple(overrides["operators"])
        return dataclasses.replace(PLANS[self.plan], **overrides)


def register_plan(plan: CampaignPlan, storage: ProjectStorage, instance: dg.DagsterInstance) -> list[str]:
    """Write every session's spec and add its partition; returns the session ids."""
    specs = plan.sessions()
    for spec in specs:
        storage.write_spec(spec)
    ids = [s.session_id for s in specs]
    demos = [s.session_id for s in specs if s.kind is SessionKind.DEMONSTRATION]
    for partitions, keys in ((sessions_partitions, ids), (demonstrations_partitions, demos)):
        existing = set(instance.get_dynamic_partitions(partitions.name))
        new = [k for k in keys if k not in existing]
        if new:
            instance.add_dynamic_partitions(partitions.name, new)
    return ids


@dg.op
def register_campaign_sessions(context: dg.OpExecutionContext, config: CampaignConfig,
                               storage: ProjectStorage) -> list[str]:
    """Registers the campaign's sessions as partitions of `recorded_session`."""
    ids = register_plan(config.to_plan(), storage, context.instance)
    context.log.info(f"registered {len(ids)} sessions: {', '.join(ids)}")
    return ids


@dg.job(description="Register a collection campaign's sessions; the campaign sensor then records them.")
def register_campaign():
    register_campaign_sessions()


@dg.sensor(
    asset_selection=[recorded_session],
    minimum_interval_seconds=30,
    description="Requests a recording for every registered session whose spec was not yet recorded.",
)
def campaign_recording_sensor(context: dg.SensorEvaluationContext, storage: ProjectStorage):
    keys = context.instance.get_dynamic_partitions(sessions_partitions.name)
    requests = []
    for key in keys:
        spec = storage.read_spec(key)
        requests.append(dg.RunRequest(run_key=f"{key}:{spec.fingerprint()}", partition_key=key))
    if not requests:
        return dg.SkipReason("no registered sessions; run the register_campaign job")
    return requests
