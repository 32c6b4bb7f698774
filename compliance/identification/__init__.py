"""Sensorless wrench estimation and masked compliance labels (Dagster-free numerics).

Array-level functions are the core; ``*_from_recording`` helpers read a
:class:`compliance.session.SessionRecording`.
"""

from compliance.identification.benchmark import (
    N_BENCHMARK_FEATURES,
    BenchmarkResult,
    BenchmarkSession,
    axes_without_labels,
    benchmark_features,
    benchmark_session,
    default_split,
    fitted_constant_stiffness,
    offline_benchmark,
    split_by_session,
)
from compliance.identification.contact_frame import (
    ContactFrame,
    ContactFrameError,
    fit_contact_frame,
    rotate_wrench,
)
from compliance.identification.labels import (
    K_BOUNDS,
    ComplianceLabels,
    extract_labels,
    labels_from_recording,
    pose6_from_pose7,
    pose_error,
    sample_rate,
)
from compliance.identification.mask import (
    SIGMA_E_DEFAULT,
    IdentifiabilityMask,
    contact_fraction,
    identifiability_mask,
)
from compliance.identification.payload import (
    PayloadEstimate,
    PayloadIdentificationError,
    StaticPoses,
    gravity_regressor,
    identify_payload,
    payload_torque,
    static_pose_means,
    static_pose_means_from_recording,
)
from compliance.identification.stats import cohens_d, contrast, geometric_mean, mann_whitney
from compliance.identification.stiffness import (
    StiffnessFit,
    fit_stiffness,
    fit_stiffness_reference,
    window_condition_number,
)
from compliance.identification.dynamics import (
    DynamicsConfig,
    FastObserverFilter,
    JointFriction,
    ObserverFilter,
    fit_joint_friction,
)
from compliance.identification.wrench import (
    FRICTION_WIDTHS,
    PAPER_STAGES,
    STAGES,
    TRANSIENT_MAX_RISE,
    NoiseFloor,
    OnlineWrenchEstimator,
    WrenchDynamicsModel,
    identify_wrench_dynamics,
    RffRidge,
    WrenchEstimator,
    WrenchStages,
    estimate_wrench_from_recording,
    fit_bias_model,
    initial_hold_mask,
    noise_floor,
    select_stage_axes,
    session_bias,
    stage_rmse,
    transient_correction,
)

from compliance.identification.validation import (
    CONTACT_PHASES,
    SOURCES,
    EpisodeSources,
    compare_sources,
    contact_coverage,
    contact_noise_floor,
    coupling_stiffness,
    episode_sources,
    episode_stiffness,
    hand_stiffness_matrix,
    in_phases,
    label_force_median,
    manner_signal,
    pooled_stage_rmse,
    rotate_stiffness,
    series_stiffness,
    tcp_jacobians,
)

__all__ = [
    "N_BENCHMARK_FEATURES", "BenchmarkResult", "BenchmarkSession", "benchmark_features", "benchmark_session",
    "axes_without_labels", "default_split", "fitted_constant_stiffness", "offline_benchmark", "split_by_session",
    "ContactFrame", "ContactFrameError", "fit_contact_frame", "rotate_wrench",
    "K_BOUNDS", "ComplianceLabels", "extract_labels", "labels_from_recording", "pose6_from_pose7", "pose_error",
    "sample_rate",
    "SIGMA_E_DEFAULT", "IdentifiabilityMask", "contact_fraction", "identifiability_mask",
    "PayloadEstimate", "PayloadIdentificationError", "StaticPoses", "gravity_regressor", "identify_payload",
    "payload_torque", "static_pose_means", "static_pose_means_from_recording",
    "cohens_d", "contrast", "geometric_mean", "mann_whitney",
    "StiffnessFit", "fit_stiffness", "fit_stiffness_reference", "window_condition_number",
    "DynamicsConfig", "FastObserverFilter", "JointFriction", "ObserverFilter", "fit_joint_friction",
    "PAPER_STAGES", "OnlineWrenchEstimator", "select_stage_axes", "WrenchDynamicsModel",
    "identify_wrench_dynamics", "FRICTION_WIDTHS",
    "STAGES", "NoiseFloor", "RffRidge", "WrenchEstimator", "WrenchStages", "estimate_wrench_from_recording",
    "fit_bias_model", "initial_hold_mask", "noise_floor", "session_bias", "stage_rmse", "TRANSIENT_MAX_RISE",
    "transient_correction",
    "CONTACT_PHASES", "SOURCES", "EpisodeSources", "compare_sources", "contact_coverage", "contact_noise_floor",
    "coupling_stiffness", "episode_sources", "episode_stiffness", "hand_stiffness_matrix", "in_phases",
    "label_force_median", "manner_signal",
    "pooled_stage_rmse", "rotate_stiffness", "series_stiffness", "tcp_jacobians",
]
