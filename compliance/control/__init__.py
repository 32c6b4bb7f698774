"""Variable-impedance control: Cartesian impedance law, stiffness shaping, temporal ensembling, safety.

Pure numpy + pinocchio on the nominal :class:`compliance.robot_model.Fr3Model`; takes ``(q, dq)``
and returns a gravity-free joint torque command (7,), so the same code drives the simulated and
the real follower.
"""

from compliance.control.ensembling import (
    ChunkScheduler,
    PolicyRunner,
    RunnerOutput,
    SchedulerConfig,
    TemporalEnsembler,
    UncoveredStepError,
    interpolate_action,
)
from compliance.control.impedance import (
    CartesianImpedanceController,
    ControllerDiagnostics,
    ImpedanceConfig,
    damping_from_stiffness,
)
from compliance.control.loop import LoopStep, VariableImpedanceLoop
from compliance.control.safety import GateDecision, SafetyConfig, SafetyGate
from compliance.control.shaping import (
    K_MAX,
    K_MIN,
    ShapingConfig,
    ShapingLog,
    ShapingStep,
    StiffnessShaper,
    contact_from_base,
    contact_to_base_stiffness,
    diagonal_gains,
)

__all__ = [
    "CartesianImpedanceController",
    "ControllerDiagnostics",
    "ImpedanceConfig",
    "damping_from_stiffness",
    "K_MIN",
    "K_MAX",
    "ShapingConfig",
    "ShapingLog",
    "ShapingStep",
    "StiffnessShaper",
    "contact_to_base_stiffness",
    "contact_from_base",
    "diagonal_gains",
    "TemporalEnsembler",
    "UncoveredStepError",
    "SchedulerConfig",
    "ChunkScheduler",
    "PolicyRunner",
    "RunnerOutput",
    "interpolate_action",
    "SafetyConfig",
    "SafetyGate",
    "GateDecision",
    "VariableImpedanceLoop",
    "LoopStep",
]
