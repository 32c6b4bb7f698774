"""One closed-loop rollout of a policy checkpoint on the simulated rig, through the evaluation's
protocol (the identified wrench estimator, the demonstrations' contact frame, the cell's rollout
length, the profile's camera size), without re-running the graph: try a checkpoint, or another
ensembling setting, on one instruction cell and read its task and pose figures.

    python -m pipelines.cli rollout --checkpoint DIR [--cell left-firmly] [--seed 100]
        [--ensemble-m 0.05] [--weighting newest|act] [--replan-every 3] [--fixed-noise] [--out rollout.mcap]

``DIR`` is a ``pretrained_model`` folder (``data/policies/<policy>-seed<k>/checkpoints/<step>/pretrained_model``)
or a training run's folder (``data/policies/ours-seed0``: its best checkpoint).
The estimator, contact frames and protocol are read from the project's Dagster instance
(``$DAGSTER_HOME``): materialize the graph once (``python -m pipelines.cli demo``) first.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

__all__ = ["rollout_with_pose", "run_checkpoint_rollout"]

#: Rollout metrics printed beside the pose figures.
METRICS = ("success", "removal", "grid_mean_removal", "rms_est", "rms_true", "contact_frac_est", "contact_frac_true",
           "false_contact_free")


def rollout_with_pose(sim, policy_fn, *, referent: str, manner: str, seed: int, duration_s: float, config,
                      estimator, contact_frame, mcap_path: str | Path, constant_k=None, policy_name: str = "policy") -> dict:
    """Run one rollout into ``mcap_path`` and return its metrics (:data:`METRICS`) and the
    :func:`~compliance.evaluation.diagnostics.closed_loop_pose` figures read back from the recording."""
    import numpy as np

    from compliance.evaluation.diagnostics import recording_pose
    from hardware.mujoco_fr3.evaluation.rollout import run_rollout
    from hardware.recording import mcap_sink_factory, read_session

    result = run_rollout(sim, policy_fn, referent=referent, manner=manner, seed=seed, config=config,
                         duration_s=duration_s, estimator=estimator, constant_k=constant_k,
                         contact_R_base=np.asarray(contact_frame.contact_R_base, float),
                         record_sink=mcap_sink_factory(Path(mcap_path)), policy_name=policy_name)
    pose = recording_pose(read_session(mcap_path), contact_frame) or {}
    out = {k: float(result.metrics[k]) for k in METRICS if k in result.metrics}
    out.update({k: v for k, v in pose.items() if not k.startswith("trace_")})
    out["wall_s"] = float(result.wall_s)
    return out


def run_checkpoint_rollout(checkpoint: str | Path, cell: str = "left-firmly", seed: int = 100,
                           ensemble_m: float = 0.05, weighting: str = "newest", out: str | Path | None = None,
                           replan_every: int = 3, fixed_noise: bool = False) -> dict:
    """:func:`rollout_with_pose` of a checkpoint on one cell ("left-firmly", ...), with the identified
    estimator and contact frame of the instance at ``$DAGSTER_HOME`` (module docstring)."""
    import numpy as np
    from dagster import DagsterInstance

    from assets.evaluation import _best_contact_frame, _rollout_estimator, _simulated_rig
    from compliance.evaluation.profiles import PROFILES
    from compliance.learning.inference import ChunkPredictor
    from hardware.mujoco_fr3.evaluation.rollout import FIXED_K, RolloutConfig, predictor_policy
    from pipelines.definitions import defs
    from resources.rig import MujocoRigResource

    referent, _, manner = cell.partition("-")
    instance = DagsterInstance.get()

    def load(key: str):
        try:
            return defs.load_asset_value(key, instance=instance)
        except Exception as err:  # the IO manager's own error says which file is missing
            raise RuntimeError(f"{key}: not materialized in this Dagster instance; run `python -m pipelines.cli demo` "
                               f"first ({err})") from err

    protocol = load("evaluation_protocol")
    if cell not in protocol["durations"]:
        raise ValueError(f"cell: expected one of {sorted(protocol['durations'])}, found {cell!r}")
    profile = PROFILES[protocol["profile"]]
    predictor = ChunkPredictor(checkpoint, device="cpu")
    cfg_k = predictor.config.execution_stiffness()
    sim = _simulated_rig(MujocoRigResource(), profile.camera_size)
    config = RolloutConfig(bias_hold_s=profile.bias_hold_s, image_size=(profile.camera_size, profile.camera_size),
                           ensemble_m=float(ensemble_m), ensemble_weighting=weighting,
                           replan_every=int(replan_every))
    with sim, tempfile.TemporaryDirectory() as tmp:
        estimator = _rollout_estimator(sim, load("payload_calibration"), load("wrench_dynamics"), load("rff_bias_model"),
                                       load("free_space_noise_floor"))
        path = Path(tmp) / "rollout.mcap"
        figures = rollout_with_pose(sim, predictor_policy(predictor, seed=seed, fixed_noise=fixed_noise), referent=referent, manner=manner,
                                    seed=seed, duration_s=float(protocol["durations"][cell]), config=config,
                                    estimator=estimator, contact_frame=_best_contact_frame(load("contact_frames")),
                                    mcap_path=path, constant_k=FIXED_K if cfg_k is None else np.asarray(cfg_k, float),
                                    policy_name=str(predictor.config.type))
        if out is not None:  # a complete recording only: moved into place once the rollout has ended
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(path), str(out))
        return figures
