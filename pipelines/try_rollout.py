"""One closed-loop rollout of a policy checkpoint on the simulated rig, through the evaluation's
protocol (the identified wrench estimator, the demonstrations' contact frame, the cell's rollout
length, the profile's camera size), without re-running the graph: try a checkpoint, or another
ensembling setting, on one instruction cell and read its task and pose figures.

    python -m pipelines.cli rollout --checkpoint DIR [--cell left-firmly] [--seed 100]
        [--ensemble-m 0.05] [--weighting newest|act] [--replan-every 3] [--fixed-noise] [--out rollout.mcap]
        [--stiffness-scale 3,3,1,1,1,1] [--stiffness-floor 300,300,0,0,0,0]
    python -m pipelines.cli rollout --checkpoint DIR --cell all --repeats 4 [--csv rollouts.csv] ...

``--cell all`` runs the evaluation's cells and rollout seeds (train seed 0), ``--repeats`` per cell,
and ends with the success count and the manner contrasts of the realized force and commanded K_x.

``DIR`` is a ``pretrained_model`` folder (``data/policies/<policy>-seed<k>/checkpoints/<step>/pretrained_model``)
or a training run's folder (``data/policies/ours-seed0``: its best checkpoint).
The estimator, contact frames and protocol are read from the project's Dagster instance
(``$DAGSTER_HOME``): materialize the graph once (``python -m pipelines.cli demo``) first.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

__all__ = ["evaluation_seeds", "rollout_with_pose", "run_checkpoint_rollout", "run_checkpoint_rollouts"]

#: Rollout metrics printed beside the pose figures.
METRICS = ("success", "removal", "grid_removal", "grid_mean_removal", "peak_est", "peak_true", "rms_est", "rms_true",
           "contact_frac_est", "contact_frac_true", "false_contact_free", "false_contact_settled", "cmd_k_x")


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
                           replan_every: int = 3, fixed_noise: bool = False, stiffness_scale=None,
                           stiffness_floor=None) -> dict:
    """:func:`rollout_with_pose` of a checkpoint on one cell ("left-firmly", ...), with the identified
    estimator and contact frame of the instance at ``$DAGSTER_HOME`` (module docstring)."""
    return run_checkpoint_rollouts(checkpoint, [(cell, seed)], ensemble_m, weighting, out, replan_every=replan_every,
                                   fixed_noise=fixed_noise, stiffness_scale=stiffness_scale,
                                   stiffness_floor=stiffness_floor)[0]


def manner_summary(rows: list[dict]) -> dict:
    """Over rollouts (dicts with ``cell`` and the figures): success count, mean removal and stall,
    and the firmly-vs-normally contrasts of the realized force (``rms_est``, linear) and the
    commanded K_x (``cmd_k_x``, on log K), as the evaluation tables compute them."""
    import numpy as np

    from compliance.identification.stats import contrast

    firm = [r for r in rows if r["cell"].endswith("-firmly")]
    normal = [r for r in rows if r["cell"].endswith("-normally")]

    def col(rs, k):
        return np.array([r[k] for r in rs if k in r and np.isfinite(r[k])], float)

    out = {"n": len(rows), "success": int(sum(r.get("success", 0.0) >= 1.0 for r in rows))}
    for k in ("removal", "grid_removal", "grid_mean_removal", "stalled_frac", "board_k_x"):
        v = col(rows, k)
        out[k] = float(v.mean()) if v.size else float("nan")
    out["realized_force"] = contrast(col(firm, "rms_est"), col(normal, "rms_est"), log=False)
    out["commanded_kx"] = contrast(col(firm, "cmd_k_x"), col(normal, "cmd_k_x"), log=True)
    return out


def rollout_constant_k(policy_k, stiffness_scale=None, stiffness_floor=None):
    """The rollout's constant K (6,): a pose-only policy's own (``policy_k``, adjusted by the scale
    and floor as :func:`~hardware.mujoco_fr3.evaluation.rollout.predictor_policy` adjusts an emitted
    K), or Fixed-K's for the initial hold of a policy that emits K (``policy_k`` None; unadjusted)."""
    import numpy as np

    from hardware.mujoco_fr3.evaluation.rollout import FIXED_K, stiffness_adjuster

    if policy_k is None:
        return np.asarray(FIXED_K, float).copy()
    adjust = stiffness_adjuster(stiffness_scale, stiffness_floor)
    lk = np.log(np.asarray(policy_k, float))
    return np.exp(lk if adjust is None else adjust(lk))


def evaluation_seeds(repeats: int, train_seed: int = 0) -> list[tuple[str, int]]:
    """The evaluation's (cell, rollout seed) pairs for ``repeats`` rollouts per cell, as
    :func:`~compliance.evaluation.profiles.evaluation_cells` draws them for ``train_seed``."""
    from compliance.evaluation.profiles import CELLS

    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, found {repeats}")
    return [(f"{ref}-{man}", int(train_seed) * 1000 + ci * 100 + rep)
            for ci, (ref, man) in enumerate(CELLS) for rep in range(repeats)]


def run_checkpoint_rollouts(checkpoint: str | Path, cells: list[tuple[str, int]], ensemble_m: float = 0.05,
                            weighting: str = "newest", out: str | Path | None = None, *, replan_every: int = 3,
                            fixed_noise: bool = False, stiffness_scale=None, stiffness_floor=None,
                            on_result=None) -> list[dict]:
    """:func:`rollout_with_pose` of a checkpoint on each (cell, seed) of ``cells``, the policy, rig
    and estimator loaded once; ``out`` keeps the MCAP of a single rollout, or is a folder for
    several (``<cell>-r<seed>.mcap``). ``stiffness_scale`` / ``stiffness_floor``: see
    :func:`~hardware.mujoco_fr3.evaluation.rollout.predictor_policy` (a pose-only policy's constant K
    gets the same, :func:`rollout_constant_k`). ``on_result(i, cell, seed,
    figures)`` is called after each rollout."""
    from dagster import DagsterInstance

    from assets.evaluation import _best_contact_frame, _rollout_estimator, _simulated_rig
    from compliance.evaluation.profiles import PROFILES
    from compliance.learning.inference import ChunkPredictor
    from hardware.mujoco_fr3.evaluation.rollout import RolloutConfig, predictor_policy, stiffness_adjuster
    from pipelines.definitions import defs
    from resources.rig import MujocoRigResource

    instance = DagsterInstance.get()

    def load(key: str):
        try:
            return defs.load_asset_value(key, instance=instance)
        except Exception as err:  # the IO manager's own error says which file is missing
            raise RuntimeError(f"{key}: not materialized in this Dagster instance; run `python -m pipelines.cli demo` "
                               f"first ({err})") from err

    protocol = load("evaluation_protocol")
    for cell, _ in cells:
        if cell not in protocol["durations"]:
            raise ValueError(f"cell: expected one of {sorted(protocol['durations'])}, found {cell!r}")
    stiffness_adjuster(stiffness_scale, stiffness_floor)  # bad settings fail before anything loads
    profile = PROFILES[protocol["profile"]]
    predictor = ChunkPredictor(checkpoint, device="cpu")
    cfg_k = predictor.config.execution_stiffness()
    constant_k = rollout_constant_k(cfg_k, stiffness_scale, stiffness_floor)
    sim = _simulated_rig(MujocoRigResource(), profile.camera_size)
    config = RolloutConfig(bias_hold_s=profile.bias_hold_s, image_size=(profile.camera_size, profile.camera_size),
                           ensemble_m=float(ensemble_m), ensemble_weighting=weighting,
                           replan_every=int(replan_every))
    results = []
    with sim, tempfile.TemporaryDirectory() as tmp:
        estimator = _rollout_estimator(sim, load("payload_calibration"), load("wrench_dynamics"), load("rff_bias_model"),
                                       load("free_space_noise_floor"))
        frame = _best_contact_frame(load("contact_frames"))
        for i, (cell, seed) in enumerate(cells):
            referent, _, manner = cell.partition("-")
            path = Path(tmp) / f"{cell}-r{seed}.mcap"
            policy = predictor_policy(predictor, seed=seed, fixed_noise=fixed_noise, stiffness_scale=stiffness_scale,
                                      stiffness_floor=stiffness_floor)
            figures = rollout_with_pose(sim, policy, referent=referent, manner=manner, seed=seed,
                                        duration_s=float(protocol["durations"][cell]), config=config,
                                        estimator=estimator, contact_frame=frame, mcap_path=path,
                                        constant_k=constant_k,
                                        policy_name=str(predictor.config.type))
            if out is not None:  # a complete recording only: moved into place once the rollout has ended
                dest = Path(out) if len(cells) == 1 else Path(out) / path.name
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(str(path), str(dest))
            results.append(figures)
            if on_result is not None:
                on_result(i, cell, seed, figures)
    return results
