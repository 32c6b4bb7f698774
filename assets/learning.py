"""Learning assets: the LeRobot dataset and the five trained compliance policies (policy x seed partitions)."""

import os
from pathlib import Path

import dagster as dg
import numpy as np

from assets.common import ALL_LABELS, ALL_SESSIONS, ALL_WRENCH, json_metadata
from assets.recording import load_recording
from compliance import identification as ident
from compliance.session import SessionRef
from resources.compute import GPU_STEP_TAGS, limit_torch_threads
from resources.storage import ProjectStorage

POLICIES = ("fixed_k", "fitted_k", "force_in", "hybrid", "ours")
REPO_ID = "free-compliance/wipe-whiteboard"


def _seeds() -> list[str]:
    """Training seeds: ``$FREE_COMPLIANCE_SEEDS`` (comma separated), default the paper's 0, 1, 2."""
    return [s.strip() for s in os.environ.get("FREE_COMPLIANCE_SEEDS", "0,1,2").split(",") if s.strip()]


policy_seed_partitions = dg.MultiPartitionsDefinition({
    "policy": dg.StaticPartitionsDefinition(list(POLICIES)),
    "seed": dg.StaticPartitionsDefinition(_seeds()),
})


def policy_folder(policy: str, seed: int, observation: str = "paper") -> str:
    """A training run's folder under ``policies/``: one per observation set, so that a run with
    another observation never resumes from this one's checkpoints."""
    return f"{policy}-seed{seed}" + ("" if observation == "paper" else f"-{observation}")


class TrainingConfig(dg.ConfigurableResource):
    """Compute settings for training: profile ("demo" | "repro" | "full"), device ("auto" | "cpu" |
    "cuda") and the policies' observation set (``compliance.learning.training.OBSERVATIONS``)."""

    profile: str = os.environ.get("FREE_COMPLIANCE_PROFILE", "demo")
    device: str = "auto"
    observation: str = os.environ.get("FREE_COMPLIANCE_OBSERVATION", "paper")

    def torch_device(self) -> str | None:
        return None if self.device == "auto" else self.device


class DatasetExportConfig(dg.Config):
    trim_hold_and_retract: bool = True
    """Episodes run from motion onset to the end of wiping: the initial still hold (there for the
    session bias) and the final retract are left out. Measured on the reproduction plan: policies
    trained with them approached the board, turned back to the start pose and stayed there
    (observations near the board are alike going in and coming out)."""


@dg.asset(group_name="learning",
          ins={"compliance_labels": ALL_LABELS, "recorded_session": ALL_SESSIONS, "estimated_wrench": ALL_WRENCH},
          kinds={"lerobot"})
def lerobot_dataset(context: dg.AssetExecutionContext, config: DatasetExportConfig,
                    compliance_labels: dict[str, ident.ComplianceLabels],
                    recorded_session: dict[str, SessionRef], estimated_wrench: dict[str, ident.WrenchStages],
                    storage: ProjectStorage) -> dict:
    """LeRobot v3 dataset of the labelled demonstrations: two cameras, state, force history, [x_eq, log K], mask."""
    from compliance.learning.dataset import export_lerobot_dataset, split_episodes
    from compliance.learning.from_session import episode_from_session

    sids = sorted(s for s in compliance_labels if s in estimated_wrench)
    if len(sids) < 3:
        raise dg.Failure(f"lerobot_dataset: expected >= 3 labelled demonstrations, found {len(sids)}")

    def episodes():
        for sid in sids:
            rec = load_recording(recorded_session[sid])
            yield episode_from_session(rec, compliance_labels[sid], estimated_wrench[sid].final,
                                       trim_hold_and_retract=config.trim_hold_and_retract)

    root = storage.root / "datasets" / REPO_ID.replace("/", "__")
    if getattr(root, "protocol", "") not in ("", "file", "local"):
        raise dg.Failure(f"lerobot_dataset: storage {storage.base_dir} is not local; LeRobot writes local files")
    summary = export_lerobot_dataset(episodes(), Path(root.path), REPO_ID)
    from compliance.learning.dataset import load_episode_meta

    meta_df = load_episode_meta(summary.root)
    split = split_episodes(meta_df, by="session", val_fraction=0.2, test_fraction=0.0, seed=0)
    context.add_output_metadata({
        "root": dg.MetadataValue.path(str(summary.root)),
        "episodes": summary.num_episodes,
        "trim_hold_and_retract": config.trim_hold_and_retract,
        "frames": summary.num_frames,
        "minutes": round(summary.minutes, 3),
        "size_mb": round(summary.size_bytes / 1e6, 3),
        "mb_per_minute": round(summary.mb_per_minute, 3),
        "split": json_metadata({k: list(map(int, v)) for k, v in split.items()}),
    })
    return {"root": str(summary.root), "repo_id": REPO_ID, "split": {k: list(map(int, v)) for k, v in split.items()},
            "episodes": sids}


@dg.asset(group_name="learning", partitions_def=policy_seed_partitions, kinds={"pytorch"}, op_tags=GPU_STEP_TAGS)
def trained_policies(context: dg.AssetExecutionContext, lerobot_dataset: dict, fitted_stiffness: np.ndarray,
                     training: TrainingConfig, storage: ProjectStorage) -> dict:
    """One trained policy checkpoint per (policy, seed), resumable, with its loss curve."""
    from compliance.learning.training import (
        TrainConfig,
        observation_overrides,
        train_policy,
    )

    keys = context.partition_key.keys_by_dimension
    policy, seed = keys["policy"], int(keys["seed"])
    out_dir = storage.root / "policies" / policy_folder(policy, seed, training.observation)
    try:
        overrides = observation_overrides(training.observation)
    except ValueError as exc:
        raise dg.Failure(f"training resource: {exc}") from None
    if policy == "fitted_k":
        overrides["fitted_stiffness"] = [float(k) for k in fitted_stiffness]
    config = TrainConfig(policy, lerobot_dataset["root"], lerobot_dataset["repo_id"], Path(out_dir.path),
                         profile=training.profile, seed=seed, episodes=lerobot_dataset["split"]["train"],
                         val_episodes=lerobot_dataset["split"].get("val") or None, config_overrides=overrides,
                         device=training.torch_device(), progress=False)
    # Partitions train side by side: share the cores (a profile's own cpu_threads takes precedence on the CPU).
    threads = config.resolved_profile().cpu_threads or limit_torch_threads()
    result = train_policy(config, log_fn=context.log.info)
    context.add_output_metadata({
        "checkpoint": dg.MetadataValue.path(str(result.checkpoint_dir)),
        "loss_curve": dg.MetadataValue.path(str(result.loss_curve_png)),
        "steps": result.steps,
        "selected_step": result.selected_step if result.selected_step is not None else -1,
        "stopped_early": result.stopped_early,
        "torch_threads": threads,
        "final_loss": round(result.final_loss, 5),
        "final_val_loss": round(result.final_val_loss, 5) if result.val_losses else -1.0,
        "losses_csv": dg.MetadataValue.path(str(result.losses_csv)),
        "train_seconds": round(result.seconds, 1),
        "steps_per_s": round(result.steps_per_s, 2),
        "resumed_from": result.resumed_from if result.resumed_from is not None else -1,
        "profile": training.profile,
        "observation": training.observation,
    })
    return {"policy": policy, "seed": seed, "checkpoint": str(result.checkpoint_dir), "steps": result.steps,
            "selected_step": result.selected_step, "stopped_early": result.stopped_early,
            "final_loss": result.final_loss, "val_losses": [[int(s), float(v)] for s, v in result.val_losses]}
