"""Closed-loop policy rollouts on the simulated follower.

One rollout (:func:`run_rollout`), at the 1 kHz control rate:

1. reset both arms at the rig's demonstration start posture (joints perturbed by
   ``N(0, start_jitter_rad)`` from ``seed``, so repeated rollouts of a deterministic policy differ)
   and take a scoring frame of the untouched board;
2. session bias: hold still for ``bias_hold_s`` (the paper's 1 s) and average the estimated
   wrench; it is subtracted from then on, and from the hold's samples of the
   force history, as the training episodes' whole-session correction does;
3. policy phase: :class:`~compliance.control.PolicyRunner` queries ``policy_fn(observation)`` every
   ``replan_every`` (3) executed action steps at 30 Hz; the chunk lands ``latency_cycles`` control
   cycles later (inference overlapping the loop, deterministically) in a
   :class:`~compliance.control.TemporalEnsembler` (``m = 0.05``, newest weighted most); the
   interpolated setpoint ``[x_eq (6), log K (6)]`` drives :class:`~compliance.control.VariableImpedanceLoop`
   (safety gate, log-space rate limit, energy tank, impedance law); the leader idles under a joint
   hold. A policy that returns no ``log_k`` (pose only, Force-In) gets ``constant_k`` (default
   Fixed-K: 300 N/m, 20 N m/rad);
4. protective stop: counted post hoc as the paper does (peak estimated force > ``force_limit``,
   40 N: metric ``stop_posthoc``); with ``live_stop`` the loop also latches a stop when the estimate
   crosses it, the target is frozen at the follower's current pose (the spring relaxes) for
   ``stop_hold_s`` and the rollout ends, flagged (``stopped``);
5. a final scoring frame; ink removal of the instructed and of the other mark
   (:class:`~hardware.mujoco_fr3.evaluation.scoring.SceneScorer`) and the simulator's ink grid as truth.

Observation passed to the policy at each query (a dict): ``images`` {"scene", "wrist"} (H, W, 3)
uint8 (rendered only at queries, resized to ``image_size`` if the rig's cameras differ); ``state``
(20,) = [q (7), dq (7), x_f (6: position, rotation vector)]; ``force_history`` (20, 6): the
trailing 500 ms of the ESTIMATED wrench: the training data's estimator run causally
(:class:`~compliance.identification.OnlineWrenchEstimator` of the given
:class:`~compliance.identification.WrenchEstimator`: payload, dynamics and friction stages, RFF
bias model on the axes where each was selected, minus the session bias), sampled as the training episodes are
(:func:`compliance.learning.from_session.force_history_indices`); with ``frozen_force=True`` the
first query's history is repeated for the whole rollout; ``task`` "wipe the {referent} mark
{manner}"; ``t`` (s since the policy phase began) and ``query`` (index).

Recorded (:class:`RolloutResult`): at ``record_hz`` (100 Hz) the estimated force and the TRUE
contact force, each the mean of its 1 kHz samples over the period (the rigid pad makes the
instantaneous force impulsive, and contact is judged on like against like), each as norm and
normal component (contact-frame z), the
applied contact-frame K (6,), the tank energy and the dropped off-diagonal fraction; at 30 Hz the
commanded log K of every executed action step. Metrics: peak and RMS (over in-contact samples,
|f| > ``contact_force``) of both forces, in-contact fractions of both, stop flags, ink removal,
commanded K geometric means, and the simulator's contact truth at ``record_hz``: the fraction of
the policy phase in which another follower geom touches anything (``other_contact_frac``) or a
joint is at a limit (``joint_limit_frac``), each change also an event of the recorded stream.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from compliance.control import (
    ImpedanceConfig,
    PolicyRunner,
    SafetyConfig,
    SchedulerConfig,
    ShapingConfig,
    TemporalEnsembler,
    VariableImpedanceLoop,
)
from compliance.control.rotations import pose6_from_pose7_one, pose7_from_pose6_one
from compliance.identification.wrench import WrenchEstimator
from compliance.learning.episode import FORCE_HISTORY_LEN, task_string
from compliance.learning.from_session import force_history_indices
from compliance.session import Phase, SessionKind, SessionMetadata, SessionSpec
from hardware.mujoco_fr3.evaluation.scoring import InkScore, SceneScorer
from hardware.mujoco_fr3.evaluation.simrig import InkWiper, LeaderHold, board_contact_frame

__all__ = [
    "FIXED_K",
    "RolloutConfig",
    "RolloutResult",
    "run_rollout",
    "predictor_policy",
    "scripted_press_policy",
    "rollout_metrics",
    "settled_free",
]

SETTLE_S = 0.05  # s after a lift-off: free motion from then on is "settled" (the observers' decay is over)
#: Fixed-K baseline stiffness (N/m x3, N m/rad x3).
FIXED_K = np.array([300.0, 300.0, 300.0, 20.0, 20.0, 20.0])


@dataclass
class RolloutConfig:
    """Settings of :func:`run_rollout` (SI units)."""

    duration_s: float = 43.5
    """Policy phase length (the paper: 200 low-level steps, about 43.5 s)."""
    bias_hold_s: float = 1.0
    action_rate_hz: float = 30.0
    replan_every: int = 3
    latency_cycles: int = 33
    """Control cycles from a query to its chunk entering the ensembler (inference time)."""
    ensemble_m: float = 0.05
    ensemble_weighting: str = "newest"
    force_limit: float = 40.0
    """Protective-stop threshold on the estimated contact force norm (N): counted post hoc on the
    peak (the paper's proxy) and, with ``live_stop``, enforced in the loop."""
    live_stop: bool = False
    """Stop the rollout when the estimate crosses ``force_limit`` (off: the paper counts stops post hoc)."""
    stop_hold_s: float = 0.25
    contact_force: float = 2.0
    """|f| above which a sample counts as in contact for the RMS (N)."""
    record_hz: float = 100.0
    stiffness_mode: str = "full"
    """"full" sends R diag(k) R^T; "diagonal" its diagonal (CRISP-style), see VariableImpedanceLoop."""
    equilibrium_velocity: bool = True
    """Damp the velocity error D (xd_eq - xd), xd_eq the rate of the ensembled setpoint (the paper's
    controller law); False damps the TCP velocity alone (xd_eq = 0), which drags against every
    stroke: at 10 cm/s and K = 150 N/m, about 2.4 N."""
    image_size: tuple[int, int] | None = None
    """(H, W) the policy expects; None: the rig's camera size."""
    start_jitter_rad: float = 0.01
    strip_fractions: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    """Times (fractions of the policy phase) of the scene frames kept for a video strip."""
    score_size: tuple[int, int] = (240, 320)
    """(H, W) of the scoring frames."""

    def validate(self) -> None:
        for name in ("duration_s", "force_limit", "record_hz", "action_rate_hz"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"RolloutConfig.{name}: expected a finite value > 0, found {v}")
        for name in ("bias_hold_s", "stop_hold_s", "contact_force", "start_jitter_rad"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"RolloutConfig.{name}: expected a finite value >= 0, found {v}")
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) < 1):
            raise ValueError(f"RolloutConfig.image_size: expected (H, W) > 0 or None, found {self.image_size}")


@dataclass
class RolloutResult:
    """One rollout: identity, metrics (a flat dict of floats/bools), traces, scoring and strip frames."""

    policy: str
    seed: int
    referent: str
    manner: str
    frozen_force: bool
    metrics: dict[str, Any]
    traces: dict[str, np.ndarray]
    ink: InkScore
    stop_reason: str | None
    frames: dict[str, np.ndarray] = field(default_factory=dict)
    """"score_start", "score_end" (H, W, 3) and "strip" (F, H, W, 3) uint8; "strip_t" (F,) s."""
    wall_s: float = 0.0

    def row(self) -> dict[str, Any]:
        """Flat record for :mod:`compliance.evaluation.tables`."""
        return {"policy": self.policy, "seed": self.seed, "referent": self.referent, "manner": self.manner,
                "frozen": self.frozen_force, **self.metrics}


# -- policies -----------------------------------------------------------------------------------
def predictor_policy(predictor, *, seed: int = 0, fixed_noise: bool = False, stiffness_scale=None,
                     stiffness_floor=None) -> Callable[[Mapping], dict]:
    """Wrap a :class:`compliance.learning.inference.ChunkPredictor` as a rollout ``policy_fn``.

    The flow-matching start noise is drawn from a generator seeded with ``seed``, so a rollout is
    reproducible: a fresh draw per query (SmolVLA's sampling, the default), or with ``fixed_noise``
    one draw for the whole rollout, so that successive chunks integrate the flow from the same
    start and, where the policy is multimodal, keep to one mode instead of the ensembling
    averaging chunks of different modes.

    ``stiffness_scale`` (6,) multiplies and ``stiffness_floor`` (6,) N/m | N m/rad bounds from below
    the stiffness the policy emits, per contact-frame axis (a diagnostic of the closed loop, not the
    paper's protocol: None, the default, leaves the policy's K as it is; a floor of 0 bounds nothing).
    The shaper's rate limit, bounds and energy tank still apply after it.
    """
    import torch

    gen = torch.Generator().manual_seed(int(seed))
    cfg = predictor.config
    shape = (1, int(cfg.chunk_size), int(cfg.max_action_dim))
    first = torch.randn(shape, generator=gen) if fixed_noise else None
    adjust = stiffness_adjuster(stiffness_scale, stiffness_floor)

    offsets = predictor.history_offsets

    def policy_fn(obs: Mapping) -> dict:
        noise = first if first is not None else torch.randn(shape, generator=gen)
        hist = None
        if offsets:  # the executed x_eq `o` action steps back; the start pose before the first steps
            steps = obs["x_eq_steps"]
            hist = np.stack([steps[max(len(steps) - o, 0)] for o in offsets])
        out = predictor.predict(obs["images"], obs["state"], obs["force_history"], obs["task"], noise=noise,
                                x_eq_history=hist)
        if adjust is not None and out.get("log_k") is not None:
            out = {**out, "log_k": adjust(out["log_k"])}
        return out

    return policy_fn


def stiffness_adjuster(scale, floor) -> Callable[[np.ndarray], np.ndarray] | None:
    """The adjustment of :func:`predictor_policy` as a function of log K (..., 6) -> adjusted copy:
    ``scale`` (6,) factors > 0, then ``floor`` (6,) N/m | N m/rad lower bounds >= 0 (0: none); both
    validated here. None when both are None (nothing to adjust)."""
    log_scale = log_floor = None
    if scale is not None:
        s = np.asarray(scale, float)
        if s.shape != (6,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError(f"stiffness_scale: expected 6 finite factors > 0 (x y z rx ry rz), found {scale}")
        log_scale = np.log(s)
    if floor is not None:
        f = np.asarray(floor, float)
        if f.shape != (6,) or not np.all(np.isfinite(f)) or np.any(f < 0):
            raise ValueError(f"stiffness_floor: expected 6 finite values >= 0 (N/m x3, N m/rad x3; 0: no floor), "
                             f"found {floor}")
        with np.errstate(divide="ignore"):
            log_floor = np.log(f)  # log 0 = -inf: no floor on that axis
    if log_scale is None and log_floor is None:
        return None

    def adjust(log_k: np.ndarray) -> np.ndarray:
        lk = np.array(log_k, dtype=float)
        if log_scale is not None:
            lk += log_scale
        if log_floor is not None:
            np.maximum(lk, log_floor, out=lk)
        return lk

    return adjust


def scripted_press_policy(rig, mark: str, *, depth: float = 0.01, k: np.ndarray | None = None, horizon: int = 32,
                          stroke_hz: float = 0.4, approach_s: float = 2.0,
                          amplitude: float | None = None) -> Callable[[Mapping], dict]:
    """A scripted chunking policy for tests and benchmarks: approach ``mark`` and wipe it.

    x_eq moves (min-jerk over ``approach_s``) from the current TCP pose to ``depth`` below the
    mark's centre along the board normal with the pad flat, then strokes along the board's u axis
    (``amplitude``: half the mark's width) at ``stroke_hz``. ``k`` (6,) contact-frame stiffness
    (None: no log K output, the rollout's constant K applies). Uses only the observation's time.
    """
    from hardware.mujoco_fr3.sessions import tool_orientation

    scene = rig.scene
    m = scene.mark(mark)
    R = scene.base_R_board
    amp = 0.5 * m.size_uv[0] if amplitude is None else float(amplitude)
    centre = scene.board_to_base(np.array([m.center_uv[0], m.center_uv[1], -depth]))
    above = scene.board_to_base(np.array([m.center_uv[0] - amp, m.center_uv[1], 0.03]))
    import pinocchio as pin

    r_tool = pin.log3(tool_orientation(scene))
    log_k = None if k is None else np.log(np.broadcast_to(np.asarray(k, float), (6,)))
    state = {"x0": None}
    dt_step = 1.0 / 30.0

    def at(t: float) -> np.ndarray:
        x0 = state["x0"]
        if t < approach_s:
            s = min(max(t / approach_s, 0.0), 1.0)
            b = s * s * s * (10 - 15 * s + 6 * s * s)
            p = x0[:3] + b * (above - x0[:3])
            # press in during the second half of the approach
            c = min(max(2 * s - 1.0, 0.0), 1.0)
            p = p + c * (centre - amp * R[:, 0] - above)
        else:
            tw = t - approach_s
            p = centre + amp * (-math.cos(2 * math.pi * stroke_hz * tw)) * R[:, 0]
        return np.concatenate([p, r_tool])

    def policy_fn(obs: Mapping) -> dict:
        if state["x0"] is None:
            state["x0"] = np.asarray(obs["state"][14:20], float)
        t0 = float(obs["t"])
        x = np.stack([at(t0 + j * dt_step) for j in range(horizon)])
        out = {"x_eq": x}
        if log_k is not None:
            out["log_k"] = np.tile(log_k, (horizon, 1))
        return out

    return policy_fn


# -- metrics ----------------------------------------------------------------------------------------
def _peak_rms(f: np.ndarray, contact: np.ndarray) -> tuple[float, float]:
    peak = float(np.max(f)) if f.size else 0.0
    rms = float(np.sqrt(np.mean(f[contact] ** 2))) if contact.any() else 0.0
    return peak, rms


def settled_free(touch: np.ndarray, settle_steps: float) -> np.ndarray:
    """Samples (bool (N,)) without contact and at least ``settle_steps`` samples after the last one
    with contact (settled from the start where there was none yet); ``touch`` bool (N,)."""
    idx = np.arange(touch.size)
    last = np.maximum.accumulate(np.where(touch, idx, -1))
    return ~touch & ((last < 0) | (idx - last >= settle_steps))


def rollout_metrics(traces: Mapping[str, np.ndarray], contact_force: float = 2.0, record_hz: float = 100.0,
                    settle_s: float = SETTLE_S) -> dict[str, float]:
    """Peak and in-contact RMS (|f| > ``contact_force``) of the estimated and true force norms and
    normal components, in-contact fraction, the share of free-motion samples (true force exactly 0:
    no eraser contact in the whole 10 ms mean) read as contact by the estimate (``false_contact_free``,
    NaN without free motion), the same share over settled free motion, at least ``settle_s`` after the
    last true contact (``false_contact_settled``: without the causal estimate's decay after a
    lift-off), and geometric means of the commanded K (6 axes). Trace rows at ``record_hz``."""
    out: dict[str, float] = {}
    contact = {}
    for src in ("est", "true"):
        fn = np.asarray(traces[f"f_{src}_norm"], float)
        fz = np.asarray(traces[f"f_{src}_normal"], float)
        c = contact[src] = fn > contact_force
        out[f"peak_{src}"], out[f"rms_{src}"] = _peak_rms(fn, c)
        out[f"peak_{src}_normal"], out[f"rms_{src}_normal"] = _peak_rms(fz, c)
        out[f"contact_frac_{src}"] = float(c.mean()) if c.size else 0.0
    free = np.asarray(traces["f_true_norm"], float) == 0.0
    out["false_contact_free"] = float(contact["est"][free].mean()) if free.any() else float("nan")
    settled = settled_free(~free, settle_s * record_hz)
    out["false_contact_settled"] = float(contact["est"][settled].mean()) if settled.any() else float("nan")
    lk = np.asarray(traces["cmd_log_k"], float)
    axes = ("x", "y", "z", "rx", "ry", "rz")
    for i, a in enumerate(axes):
        out[f"cmd_k_{a}"] = float(np.exp(lk[:, i].mean())) if lk.shape[0] else float("nan")
    return out


# -- the rollout ------------------------------------------------------------------------------------
class PolicyCameras:
    """Renders the rig's cameras for the policy at ``size`` (H, W) (default each camera's own size),
    without shadows and reflections (4x cheaper on a software GL)."""

    def __init__(self, rig, size: tuple[int, int] | None = None) -> None:
        self.rig = rig
        self.names = tuple(cam.name for cam in rig.config.cameras)
        self._hw = {cam.name: (cam.height, cam.width) if size is None else (int(size[0]), int(size[1]))
                    for cam in rig.config.cameras}
        self.n_renders = 0

    def capture(self) -> dict[str, np.ndarray]:
        self.n_renders += 1
        return {name: self.rig.render_camera(name, *hw) for name, hw in self._hw.items()}

    def close(self) -> None:
        """Nothing to release: the rig owns its renderers."""


class LazyImages(Mapping):
    """Camera name -> image, rendered on first access (scripted policies never pay for frames)."""

    def __init__(self, cameras: PolicyCameras, on_render=None) -> None:
        self._cams = cameras
        self._names = cameras.names
        self._frames: dict[str, np.ndarray] | None = None
        self._on_render = on_render

    def _get(self) -> dict[str, np.ndarray]:
        if self._frames is None:
            self._frames = self._cams.capture()
            if self._on_render is not None:
                self._on_render(self._frames)
        return self._frames

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._names:
            raise KeyError(key)
        return self._get()[key]

    def __iter__(self):
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    @property
    def rendered(self) -> bool:
        return self._frames is not None


@dataclass(frozen=True)
class _Timeline:
    """Cycle counts of one rollout at control period ``dt`` (s): bias hold, policy phase, stop hold."""

    dt: float
    n_hold: int
    n_policy: int
    n_stop: int

    @classmethod
    def of(cls, cfg: RolloutConfig, duration: float, dt: float) -> _Timeline:
        return cls(dt, int(round(cfg.bias_hold_s / dt)), int(round(duration / dt)), int(round(cfg.stop_hold_s / dt)))

    @property
    def n_max(self) -> int:
        return self.n_hold + self.n_policy + self.n_stop + 1

    def policy_time(self, k: int) -> float:
        """Seconds since the policy phase began at cycle ``k`` (negative during the hold)."""
        return (k - self.n_hold) * self.dt


class ObservationBuilder:
    """The policy's observation at a query cycle (module docstring): images, state, force history, task.

    ``f_est`` (n_max, 6) is the 1 kHz estimated wrench the loop fills; the history reads its trailing
    500 ms. With ``frozen_force`` the first query's history is returned for every later query.
    ``on_frames(t, frames)`` receives the policy frames when a policy looks at them.
    """

    def __init__(self, cameras: PolicyCameras, f_est: np.ndarray, timeline: _Timeline, task: str, *,
                 frozen_force: bool = False, on_frames: Callable[[float, dict], None] | None = None) -> None:
        self.cameras = cameras
        self.f_est = f_est
        self.timeline = timeline
        self.task = task
        self.frozen_force = bool(frozen_force)
        self.on_frames = on_frames
        self.n_queries = 0
        self._frozen: np.ndarray | None = None
        #: executed x_eq positions (3,) m, one per action step, oldest first (the start pose first).
        self.x_eq_steps: list[np.ndarray] = []

    def force_history(self, k: int) -> np.ndarray:
        """(FORCE_HISTORY_LEN, 6) estimated wrench at the training episodes' sample offsets before cycle ``k``."""
        idx = force_history_indices(np.array([k]), 1.0 / self.timeline.dt)[0]
        hist = self.f_est[np.minimum(idx, k)].copy()
        if self.frozen_force:
            if self._frozen is None:
                self._frozen = hist
            hist = self._frozen.copy()
        if hist.shape != (FORCE_HISTORY_LEN, 6):
            raise RuntimeError(f"force history: expected ({FORCE_HISTORY_LEN}, 6), found {hist.shape}")
        return hist

    def build(self, k: int, s) -> dict:
        """Observation dict at cycle ``k`` from the rig state ``s`` read this cycle."""
        t = k * self.timeline.dt
        on_render = None if self.on_frames is None else (lambda frames: self.on_frames(t, frames))
        state = np.concatenate([s.follower.q, s.follower.dq, pose6_from_pose7_one(s.follower.pose)])
        q_i = self.n_queries
        self.n_queries += 1
        return {"images": LazyImages(self.cameras, on_render), "state": state, "force_history": self.force_history(k),
                "task": self.task, "t": self.timeline.policy_time(k), "query": q_i, "x_eq_steps": self.x_eq_steps}


class ChunkSource:
    """Calls the policy and returns its chunk as ``[x_eq (6), log K (6)]`` rows (H, 12), validated;
    a policy without ``log_k`` gets ``log_k_const`` (6,)."""

    def __init__(self, policy_fn: Callable[[Mapping], Mapping], log_k_const: np.ndarray) -> None:
        self.policy_fn = policy_fn
        self.log_k_const = log_k_const
        self.has_log_k: bool | None = None

    def __call__(self, obs: Mapping) -> np.ndarray:
        out = self.policy_fn(obs)
        x = np.asarray(out["x_eq"], float)
        if x.ndim != 2 or x.shape[1] != 6:
            raise ValueError(f"policy output x_eq: expected shape (H, 6), found {x.shape}")
        lk = out.get("log_k") if isinstance(out, Mapping) else None
        self.has_log_k = lk is not None
        lk = np.tile(self.log_k_const, (x.shape[0], 1)) if lk is None else np.asarray(lk, float)
        if lk.shape != x.shape:
            raise ValueError(f"policy output log_k: expected shape {x.shape}, found {lk.shape}")
        return np.hstack([x, lk])


class RolloutRecorder:
    """Everything a rollout keeps: 1 kHz estimated wrench, ``record_hz`` traces, commanded log K,
    video-strip frames, and (with a sink) the rig state, truth channels, policy frames and events.

    Trace rows at ``record_hz``: the estimated and the true contact wrench, each averaged over the
    period (the 1 kHz estimate is kept whole), each as norm and contact-frame normal (``z_c`` (3,), the contact frame's z in
    the base frame), tank energy, dropped off-diagonal fraction, applied K (6,).
    """

    _COLS = ("f_est_norm", "f_est_normal", "f_true_norm", "f_true_normal", "tank", "dropped")

    def __init__(self, rig, timeline: _Timeline, record_hz: float, z_c: np.ndarray, sink=None, layout=None) -> None:
        self.rig = rig
        self.timeline = timeline
        n_max = timeline.n_max
        self.f_est = np.zeros((n_max, 6))
        self.every = max(1, int(round(1.0 / (record_hz * timeline.dt))))
        n = n_max // self.every + 2
        self.t = np.zeros(n)
        self.cols = {k: np.zeros(n) for k in self._COLS}
        self.k_applied = np.zeros((n, 6))
        self.n = 0
        self.z_c = z_c
        self._w_true_acc = np.zeros(6)
        self._w_est_acc = np.zeros(6)
        self.cmd_t: list[float] = []
        self.cmd_log_k: list[np.ndarray] = []
        self.strip_frames: list[np.ndarray] = []
        self.strip_t: list[float] = []
        self.sink = sink
        if sink is not None:
            self._sl = layout.slices()
            self._sample = np.zeros(layout.width)

    # -- sink ------------------------------------------------------------------------------------
    def event(self, t: float, name: str, payload: dict) -> None:
        if self.sink is not None:
            self.sink.write_event(t, name, payload)

    def frames(self, t: float, frames: Mapping[str, np.ndarray]) -> None:
        if self.sink is not None:
            for name, img in frames.items():
                self.sink.write_frame(name, t, img)

    def state(self, k: int, s, tau_f, tau_l, w_true, x_eq, k_app, phase) -> None:
        """One control cycle into the sink: the state read at cycle ``k``, the commands, truth."""
        if self.sink is None:
            return
        sample, sl = self._sample, self._sl
        sample[sl["leader.q"]], sample[sl["leader.dq"]] = s.leader.q, s.leader.dq
        sample[sl["leader.tau_J"]], sample[sl["leader.tau_cmd"]], sample[sl["leader.pose"]] = s.leader.tau_J, tau_l, s.leader.pose
        sample[sl["follower.q"]], sample[sl["follower.dq"]] = s.follower.q, s.follower.dq
        sample[sl["follower.tau_J"]], sample[sl["follower.tau_cmd"]], sample[sl["follower.pose"]] = s.follower.tau_J, tau_f, s.follower.pose
        sample[sl["phase"]] = phase
        sample[sl["calibration_pose"]] = -1
        if "truth.contact_wrench" in sl:
            sample[sl["truth.contact_wrench"]] = w_true
            sample[sl["truth.intent_pose"]] = pose7_from_pose6_one(x_eq)
            sample[sl["truth.hand_stiffness"]] = k_app
            sample[sl["truth.hand_damping"]] = 2.0 * np.sqrt(k_app)
            sample[sl["truth.intended_force"]] = 0.0
            sample[sl["truth.ink_remaining"]] = self.rig.ink_remaining()
        self.sink.write_state(k * self.timeline.dt, sample)

    def close(self) -> None:
        if self.sink is not None:
            self.sink.close(complete=True)

    # -- traces ----------------------------------------------------------------------------------
    def command(self, k: int, log_k: np.ndarray) -> None:
        """The log K (6,) of an action step executed from cycle ``k``."""
        self.cmd_t.append(self.timeline.policy_time(k))
        self.cmd_log_k.append(log_k.copy())

    def strip(self, k: int, image: np.ndarray) -> None:
        self.strip_frames.append(image)
        self.strip_t.append(self.timeline.policy_time(k))

    def cycle(self, k: int, w_est: np.ndarray, w_true: np.ndarray, tank: float, dropped: float, k_app: np.ndarray) -> None:
        """After the step of cycle ``k``: accumulate the estimated and true wrench, add a trace row every period."""
        self._w_true_acc += w_true
        self._w_est_acc += w_est
        if (k + 1) % self.every:
            return
        wt = self._w_true_acc / self.every
        self._w_true_acc[:] = 0.0
        w_est = self._w_est_acc / self.every
        self._w_est_acc[:] = 0.0
        i = self.n
        if i >= self.t.shape[0]:
            return
        z = self.z_c
        c = self.cols
        self.t[i] = self.timeline.policy_time(k)
        c["f_est_norm"][i] = math.sqrt(float(w_est[:3] @ w_est[:3]))
        c["f_est_normal"][i] = float(w_est[:3] @ z)
        c["f_true_norm"][i] = math.sqrt(float(wt[:3] @ wt[:3]))
        c["f_true_normal"][i] = float(wt[:3] @ z)
        c["tank"][i], c["dropped"][i] = tank, dropped
        self.k_applied[i] = k_app
        self.n += 1

    def traces(self, k_end: int) -> dict[str, np.ndarray]:
        """Trace arrays (see :class:`RolloutResult`), the 1 kHz estimate up to cycle ``k_end``."""
        n = self.n
        out = {"t": self.t[:n].copy(), "k_applied": self.k_applied[:n].copy()}
        out.update({k: v[:n].copy() for k, v in self.cols.items()})
        out["f_est_1khz"] = self.f_est[:k_end].copy()
        out["cmd_t"] = np.asarray(self.cmd_t)
        out["cmd_log_k"] = np.asarray(self.cmd_log_k).reshape(-1, 6)
        pol = out["t"] >= 0.0
        for key in ("f_est_norm", "f_est_normal", "f_true_norm", "f_true_normal"):
            out[key + "_policy"] = out[key][pol]
        return out


def _open_sink(rig, record_sink, policy: str, seed: int, referent: str, manner: str, duration: float):
    spec = SessionSpec(session_id=f"rollout-{policy}-{referent}-{manner}-s{seed}", kind=SessionKind.DEMONSTRATION,
                       seed=int(seed), duration_s=duration, operator=f"policy:{policy}", referent=referent,
                       manner=manner, cameras=True)
    if hasattr(rig, "metadata_for"):
        meta = rig.metadata_for(spec)
        meta = replace(meta, extra={**meta.extra, "rollout": {"policy": policy}})
    else:
        meta = SessionMetadata(spec=spec, rig=rig.settings, software_version="0", control_hz=1.0 / rig.dt,
                               extra={"rollout": {"policy": policy}})
    layout = rig.channel_layout
    return record_sink(meta, layout), layout


@dataclass
class _LoopEnd:
    k_end: int
    """Cycles run."""
    stop_at: int | None
    """Cycle of the protective stop (None: none)."""
    bias: np.ndarray
    """Session bias (6,) subtracted from the estimate after the hold."""
    truth: dict
    """Fractions of the policy phase with other follower contacts / a joint at its limit."""


class RolloutForceEstimate:
    """The rollout's wrench estimate, cycle by cycle: ``estimator`` run online (as the training data
    were estimated offline), the session bias the mean estimate over the first ``n_hold`` cycles, subtracted from then on and from the hold's samples already in ``f_est`` (n_max, 6), so
    the first force history is corrected like the training episodes' whole-session correction."""

    def __init__(self, estimator: WrenchEstimator, n_hold: int, f_est: np.ndarray) -> None:
        self.online = estimator.online()
        self.n_hold = int(n_hold)
        self.f_est = f_est
        self.bias = np.zeros(6)
        self._acc = np.zeros(6)

    def update(self, k: int, q: np.ndarray, dq: np.ndarray, tau_J: np.ndarray) -> np.ndarray:
        """Estimate (6,) of cycle ``k`` (consecutive cycles from 0), also written to ``f_est[k]``."""
        w = self.online.update(q, dq, tau_J)
        if k < self.n_hold:
            self._acc += w
        elif k == self.n_hold:
            self.bias = self._acc / max(1, self.n_hold)
            self.online.set_bias(self.bias)
            self.f_est[:k] -= self.bias
            w = w - self.bias
        self.f_est[k] = w
        return w


class _ContactTruth:
    """Samples the simulator's contact truth (other follower geoms touching, joints at a limit),
    writing an event to the rollout's stream whenever either changes."""

    def __init__(self, rig, rec: RolloutRecorder, dt: float) -> None:
        self.rig, self.rec, self.dt = rig, rec, dt
        self.k: list[int] = []
        self.other: list[bool] = []
        self.limit: list[bool] = []
        self._last = ((), ())

    def sample(self, k: int) -> None:
        names, joints = self.rig.contact_truth()
        if (names, joints) != self._last:
            if names != self._last[0]:
                self.rec.event(k * self.dt, "follower_contact", {"geoms": list(names)})
            if joints != self._last[1]:
                self.rec.event(k * self.dt, "joint_limit", {"joints": list(joints)})
            self._last = (names, joints)
        self.k.append(k)
        self.other.append(bool(names))
        self.limit.append(bool(joints))

    def fractions(self, n_hold: int) -> dict:
        k = np.asarray(self.k)
        sel = k >= n_hold
        frac = (lambda v: float(np.asarray(v)[sel].mean()) if sel.any() else 0.0)
        return {"other_contact_frac": frac(self.other), "joint_limit_frac": frac(self.limit)}


def _control_loop(rig, est: WrenchEstimator, loop: VariableImpedanceLoop, hold: LeaderHold, runner: PolicyRunner,
                  obs: ObservationBuilder, rec: RolloutRecorder, scorer: SceneScorer, wiper: InkWiper,
                  cfg: RolloutConfig, tl: _Timeline, x_start: np.ndarray, k_const: np.ndarray) -> _LoopEnd:
    """The 1 kHz loop: bias hold, policy phase, protective stop (module docstring, steps 2-4)."""
    dt, n_hold = tl.dt, tl.n_hold
    strip_cycles = sorted({n_hold + min(int(round(f * tl.n_policy)), tl.n_policy - 1) for f in cfg.strip_fractions})
    force = RolloutForceEstimate(est, n_hold, rec.f_est)
    truth = _ContactTruth(rig, rec, dt)
    stop_at: int | None = None
    x_stop = None
    k_end = tl.n_max - 1
    phase_val = int(Phase.HOLD)
    rec.event(0.0, "phase", {"phase": "hold", "value": phase_val})
    for k in range(tl.n_max - 1):
        s = rig.read_state()
        fq, fdq = s.follower.q, s.follower.dq
        # wrench estimate from the torques measured last cycle: the training estimator, causal
        w_est = force.update(k, fq, fdq, s.follower.tau_J)
        if k == n_hold:
            phase_val = int(Phase.MOVING)
            rec.event(k * dt, "phase", {"phase": "policy", "value": phase_val, "bias": force.bias.tolist()})
        xd_eq = None
        if k < n_hold:
            x_eq, k_cmd = x_start, k_const
        elif stop_at is None:
            out = runner.tick(lambda: obs.build(k, s))
            sp = out.setpoint
            x_eq, k_cmd = sp[:6], np.exp(sp[6:])
            if cfg.equilibrium_velocity:
                xd_eq = out.setpoint_rate[:6]
            if not out.starved and runner.scheduler.is_step_start(out.cycle):
                rec.command(k, sp[6:])
                obs.x_eq_steps.append(sp[:3].copy())
            if k in strip_cycles:
                rec.strip(k, scorer.render(show_arm=True))
        else:
            x_eq, k_cmd = x_stop, loop.last.k_applied
        tau = loop.step(fq, fdq, x_eq, k_cmd, f_est=w_est if k >= n_hold and cfg.live_stop else None, xd_eq=xd_eq)
        tau_l = hold.torque(s.leader.q, s.leader.dq)
        rig.send_torques(tau_l, tau)
        rig.step()
        w_true = rig.true_contact_wrench()
        wiper.add(w_true)
        rec.state(k, s, tau, tau_l, w_true, x_eq, loop.last.k_applied, phase_val)
        rec.cycle(k, w_est, w_true, loop.shaper.energy, loop.last.dropped_fraction, loop.last.k_applied)
        if k % rec.every == 0:
            truth.sample(k)
        if stop_at is None and k >= n_hold and loop.last.stopped:
            stop_at = k
            x_stop = pose6_from_pose7_one(rig.read_state().follower.pose)
            rec.event(k * dt, "protective_stop", {"reason": loop.gate.stop_reason or ""})
        if stop_at is not None and k >= stop_at + tl.n_stop:
            k_end = k + 1
            break
        if stop_at is None and k + 1 >= n_hold + tl.n_policy:
            k_end = k + 1
            break
    return _LoopEnd(k_end, stop_at, force.bias, truth.fractions(n_hold))


def run_rollout(
    rig,
    policy_fn: Callable[[Mapping], Mapping],
    *,
    referent: str,
    manner: str,
    duration_s: float | None = None,
    seed: int = 0,
    config: RolloutConfig | None = None,
    estimator: WrenchEstimator | None = None,
    constant_k: np.ndarray | None = None,
    contact_R_base: np.ndarray | None = None,
    frozen_force: bool = False,
    record_sink=None,
    policy_name: str = "policy",
    impedance: ImpedanceConfig | None = None,
    shaping: ShapingConfig | None = None,
    scorer: SceneScorer | None = None,
) -> RolloutResult:
    """Run one closed-loop rollout on a connected :class:`hardware.rig.SimulatedRig` (module docstring).

    Args:
        policy_fn: observation dict -> {"x_eq": (H, 6) base frame [m, rotvec], "log_k": (H, 6)
            contact frame, optional}; e.g. :func:`predictor_policy` or :func:`scripted_press_policy`.
        referent, manner: the instruction cell.
        duration_s: policy phase length (default ``config.duration_s``).
        estimator: the wrench estimator with the identified payload and RFF bias model (None: the
            nominal model only, the session bias still removes the static offset).
        constant_k: stiffness (6,) for policies without log K output (default :data:`FIXED_K`).
        contact_R_base: (3, 3) the contact frame of the policy's log K (default the board frame).
        record_sink: a :class:`hardware.rig.SinkFactory` (e.g. ``mcap_sink_factory(path)``) to stream
            the rollout (rig state and truth channels, policy frames, events) for Foxglove.
        scorer: reuse a :class:`SceneScorer` across rollouts.
    """
    cfg = config or RolloutConfig()
    cfg.validate()
    task = task_string(referent, manner)
    duration = float(cfg.duration_s if duration_s is None else duration_s)
    if not duration > 0:
        raise ValueError(f"duration_s: expected > 0 s, found {duration}")
    k_const = FIXED_K.copy() if constant_k is None else np.asarray(constant_k, float)
    if k_const.shape != (6,) or np.any(k_const <= 0):
        raise ValueError(f"constant_k: expected (6,) positive stiffnesses, found {constant_k!r}")
    log_k_const = np.log(k_const)
    contact_R_base = board_contact_frame(rig.scene) if contact_R_base is None else np.asarray(contact_R_base, float)
    tl = _Timeline.of(cfg, duration, rig.dt)
    est = estimator if estimator is not None else WrenchEstimator(rig.fr3)
    rng = np.random.default_rng([int(seed), 0x4011])

    # 1. start posture and the untouched board
    q0 = rig.postures.start + rng.normal(0.0, cfg.start_jitter_rad, 7) if cfg.start_jitter_rad > 0 else rig.postures.start.copy()
    rig.reset_posture(rig.postures.start, q0, seed=int(seed))
    cams = PolicyCameras(rig, cfg.image_size)
    sc = scorer if scorer is not None else SceneScorer(rig, width=cfg.score_size[1], height=cfg.score_size[0])
    score_start = sc.render()
    loop = VariableImpedanceLoop(rig.fr3, impedance if impedance is not None else ImpedanceConfig(q_null=rig.postures.null.copy()),
                                 shaping if shaping is not None else ShapingConfig(record=False),
                                 SafetyConfig(force_limit=cfg.force_limit), stiffness_mode=cfg.stiffness_mode)
    s0 = rig.read_state()
    x_start = pose6_from_pose7_one(s0.follower.pose)
    loop.reset(s0.follower.q, k0=k_const, base_R_contact=contact_R_base.T, x_eq=x_start)

    sink = layout = None
    if record_sink is not None:
        sink, layout = _open_sink(rig, record_sink, policy_name, seed, referent, manner, cfg.bias_hold_s + duration)
    rec = RolloutRecorder(rig, tl, cfg.record_hz, contact_R_base[2].copy(), sink, layout)
    obs = ObservationBuilder(cams, rec.f_est, tl, task, frozen_force=frozen_force, on_frames=rec.frames)
    obs.x_eq_steps.append(x_start[:3].copy())
    chunks = ChunkSource(policy_fn, log_k_const)
    runner = PolicyRunner(
        chunks,
        SchedulerConfig(action_rate_hz=cfg.action_rate_hz, replan_every=cfg.replan_every, latency_cycles=cfg.latency_cycles),
        TemporalEnsembler(m=cfg.ensemble_m, weighting=cfg.ensemble_weighting),
    )
    runner.reset(np.concatenate([x_start, log_k_const]))

    wall0 = time.perf_counter()
    end = _control_loop(rig, est, loop, LeaderHold(rig.postures.start), runner, obs, rec, sc, InkWiper(rig), cfg, tl,
                        x_start, k_const)
    wall = time.perf_counter() - wall0
    # 5. the final frame and the scores
    score_end = sc.render()
    ink = sc.score(score_start, score_end, referent)
    if scorer is None:
        sc.close()
    cams.close()
    rec.close()

    traces = rec.traces(end.k_end)
    metrics = _rollout_summary(traces, end, tl, cfg, ink, {
        "n_queries": runner.n_queries, "n_starved": runner.n_starved, "n_renders": cams.n_renders,
        "policy_log_k": bool(chunks.has_log_k),
    }, realtime_factor=end.k_end * tl.dt / wall if wall > 0 else float("inf"))
    frames = {"score_start": score_start, "score_end": score_end,
              "strip": np.stack(rec.strip_frames) if rec.strip_frames else np.zeros((0, *score_start.shape), np.uint8),
              "strip_t": np.asarray(rec.strip_t)}
    return RolloutResult(policy=policy_name, seed=int(seed), referent=referent, manner=manner,
                         frozen_force=bool(frozen_force), metrics=metrics, traces=traces, ink=ink,
                         stop_reason=loop.gate.stop_reason, frames=frames, wall_s=wall)


def _rollout_summary(traces: Mapping[str, np.ndarray], end: _LoopEnd, tl: _Timeline, cfg: RolloutConfig,
                     ink: InkScore, counts: Mapping[str, Any], realtime_factor: float) -> dict[str, Any]:
    """Metrics of the policy phase (:func:`rollout_metrics`, the 1 kHz peak of the estimate), the
    stop, the ink scores, the policy ``counts`` and the controller's tank and off-diagonal figures."""
    metrics = rollout_metrics({k.replace("_policy", ""): v for k, v in traces.items() if k.endswith("_policy")}
                              | {"cmd_log_k": traces["cmd_log_k"]}, cfg.contact_force, cfg.record_hz)
    # the peak of the estimate at 1 kHz (the protective stop watches every cycle)
    f1 = traces["f_est_1khz"][tl.n_hold:end.k_end, :3]
    if f1.shape[0]:
        metrics["peak_est"] = max(metrics["peak_est"], float(np.sqrt((f1 * f1).sum(1)).max()))
    stop_at = end.stop_at
    metrics.update({
        "success": bool(ink.success), "removal": ink.removal, "removal_other": ink.removal_other,
        "grid_removal": ink.grid_removal, "grid_removal_other": ink.grid_removal_other,
        "grid_mean_removal": ink.grid_mean_removal, "stopped": stop_at is not None,
        "t_stop": tl.policy_time(stop_at) if stop_at is not None else float("nan"),
        "duration_s": tl.policy_time(end.k_end), **counts, "bias_norm": float(np.linalg.norm(end.bias[:3])),
        **end.truth, "stop_posthoc": bool(metrics["peak_est"] > cfg.force_limit), "live_stop": bool(cfg.live_stop),
        "realtime_factor": realtime_factor,
        "tank_min": float(traces["tank"].min()) if traces["tank"].size else float("nan"),
        "dropped_fraction_mean": float(traces["dropped"].mean()) if traces["dropped"].size else 0.0,
    })
    return metrics
