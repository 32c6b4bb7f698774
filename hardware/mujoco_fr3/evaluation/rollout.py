"""Closed-loop policy rollouts on the simulated follower.

One rollout (:func:`run_rollout`), at the 1 kHz control rate:

1. reset both arms at the rig's demonstration start posture (joints perturbed by
   ``N(0, start_jitter_rad)`` from ``seed``, so repeated rollouts of a deterministic policy differ)
   and take a scoring frame of the untouched board;
2. session bias: hold still for ``bias_hold_s`` (the paper's 1 s) and average the estimated
   wrench (payload stage); it is subtracted from then on;
3. policy phase: :class:`~compliance.control.PolicyRunner` queries ``policy_fn(observation)`` every
   ``replan_every`` (3) executed action steps at 30 Hz; the chunk lands ``latency_cycles`` control
   cycles later (inference overlapping the loop, deterministically) in a
   :class:`~compliance.control.TemporalEnsembler` (``m = 0.05``, newest weighted most); the
   interpolated setpoint ``[x_eq (6), log K (6)]`` drives :class:`~compliance.control.VariableImpedanceLoop`
   (safety gate, log-space rate limit, energy tank, impedance law); the leader idles under a joint
   hold. A policy that returns no ``log_k`` (pose only, Force-In) gets ``constant_k`` (default
   Fixed-K: 300 N/m, 20 N m/rad);
4. protective stop: when the estimated contact force norm exceeds ``force_limit`` (40 N) the loop
   latches a stop, the target is frozen at the follower's current pose (the spring relaxes) for
   ``stop_hold_s`` and the rollout ends, flagged;
5. a final scoring frame; ink removal of the instructed and of the other mark
   (:class:`~hardware.mujoco_fr3.evaluation.scoring.SceneScorer`) and the simulator's ink grid as truth.

Observation passed to the policy at each query (a dict): ``images`` {"scene", "wrist"} (H, W, 3)
uint8 (rendered only at queries, resized to ``image_size`` if the rig's cameras differ); ``state``
(20,) = [q (7), dq (7), x_f (6: position, rotation vector)]; ``force_history`` (20, 6): the
trailing 500 ms of the ESTIMATED wrench (joint torques through
:class:`~compliance.identification.WrenchEstimator` with the identified payload and RFF bias model,
minus the session bias), sampled as the training episodes are
(:func:`compliance.learning.from_session.force_history_indices`); with ``frozen_force=True`` the
first query's history is repeated for the whole rollout; ``task`` "wipe the {referent} mark
{manner}"; ``t`` (s since the policy phase began) and ``query`` (index).

Recorded (:class:`RolloutResult`): at ``record_hz`` (100 Hz) the estimated force (latest 1 kHz
estimate) and the TRUE contact force (mean of the 1 kHz sensor over each period: the rigid pad
makes the instantaneous force impulsive), each as norm and normal component (contact-frame z), the
applied contact-frame K (6,), the tank energy and the dropped off-diagonal fraction; at 30 Hz the
commanded log K of every executed action step. Metrics: peak and RMS (over in-contact samples,
|f| > ``contact_force``) of both forces, stop flag, ink removal, commanded K geometric means.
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
from compliance.identification.wrench import WrenchEstimator
from compliance.learning.episode import FORCE_HISTORY_LEN, task_string
from compliance.learning.from_session import force_history_indices
from compliance.session import Phase, SessionKind, SessionMetadata, SessionSpec
from hardware.mujoco_fr3.evaluation.scoring import InkScore, SceneScorer
from hardware.mujoco_fr3.evaluation.simrig import (
    InkWiper,
    LeaderHold,
    board_contact_frame,
    pose6_from_pose7_one,
    pose7_from_pose6_one,
)

__all__ = [
    "FIXED_K",
    "RolloutConfig",
    "RolloutResult",
    "run_rollout",
    "predictor_policy",
    "scripted_press_policy",
    "rollout_metrics",
]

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
    """Protective stop above this estimated contact force norm (N)."""
    stop_hold_s: float = 0.25
    contact_force: float = 2.0
    """|f| above which a sample counts as in contact for the RMS (N)."""
    record_hz: float = 100.0
    stiffness_mode: str = "full"
    """"full" sends R diag(k) R^T; "diagonal" its diagonal (CRISP-style), see VariableImpedanceLoop."""
    image_size: tuple[int, int] | None = None
    """(H, W) the policy expects; None: the rig's camera size."""
    start_jitter_rad: float = 0.01
    estimate_every: int = 1
    """Estimate the wrench every this many cycles (held in between)."""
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
        if int(self.estimate_every) != self.estimate_every or self.estimate_every < 1:
            raise ValueError(f"RolloutConfig.estimate_every: expected an integer >= 1, found {self.estimate_every}")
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
def predictor_policy(predictor, *, seed: int = 0) -> Callable[[Mapping], dict]:
    """Wrap a :class:`compliance.learning.inference.ChunkPredictor` as a rollout ``policy_fn``.

    The flow-matching start noise is drawn from a generator seeded with ``seed``, so a rollout is
    reproducible.
    """
    import torch

    gen = torch.Generator().manual_seed(int(seed))
    cfg = predictor.config
    shape = (1, int(cfg.chunk_size), int(cfg.max_action_dim))

    def policy_fn(obs: Mapping) -> dict:
        noise = torch.randn(shape, generator=gen)
        return predictor.predict(obs["images"], obs["state"], obs["force_history"], obs["task"], noise=noise)

    return policy_fn


def scripted_press_policy(rig, mark: str, *, depth: float = 0.01, k: np.ndarray | None = None, horizon: int = 32,
                          stroke_hz: float = 0.4, approach_s: float = 2.0, amplitude: float | None = None,
                          R_contact_from_base: np.ndarray | None = None) -> Callable[[Mapping], dict]:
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


def rollout_metrics(traces: Mapping[str, np.ndarray], contact_force: float = 2.0) -> dict[str, float]:
    """Peak and in-contact RMS (|f| > ``contact_force``) of the estimated and true force norms and
    normal components, in-contact fraction, and geometric means of the commanded K (6 axes)."""
    out: dict[str, float] = {}
    for src in ("est", "true"):
        fn = np.asarray(traces[f"f_{src}_norm"], float)
        fz = np.asarray(traces[f"f_{src}_normal"], float)
        c = fn > contact_force
        out[f"peak_{src}"], out[f"rms_{src}"] = _peak_rms(fn, c)
        out[f"peak_{src}_normal"], out[f"rms_{src}_normal"] = _peak_rms(fz, c)
        out[f"contact_frac_{src}"] = float(c.mean()) if c.size else 0.0
    lk = np.asarray(traces["cmd_log_k"], float)
    axes = ("x", "y", "z", "rx", "ry", "rz")
    for i, a in enumerate(axes):
        out[f"cmd_k_{a}"] = float(np.exp(lk[:, i].mean())) if lk.shape[0] else float("nan")
    return out


# -- the rollout ------------------------------------------------------------------------------------
class _Recorder:
    def __init__(self, n: int) -> None:
        self.t = np.zeros(n)
        self.cols = {k: np.zeros(n) for k in ("f_est_norm", "f_est_normal", "f_true_norm", "f_true_normal", "tank",
                                               "dropped")}
        self.k_applied = np.zeros((n, 6))
        self.n = 0

    def add(self, t, fe_n, fe_z, ft_n, ft_z, tank, dropped, k) -> None:
        i = self.n
        if i >= self.t.shape[0]:
            return
        self.t[i] = t
        c = self.cols
        c["f_est_norm"][i], c["f_est_normal"][i], c["f_true_norm"][i], c["f_true_normal"][i] = fe_n, fe_z, ft_n, ft_z
        c["tank"][i], c["dropped"][i] = tank, dropped
        self.k_applied[i] = k
        self.n += 1

    def arrays(self) -> dict[str, np.ndarray]:
        n = self.n
        out = {"t": self.t[:n].copy(), "k_applied": self.k_applied[:n].copy()}
        out.update({k: v[:n].copy() for k, v in self.cols.items()})
        return out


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
    R_contact_from_base: np.ndarray | None = None,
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
        R_contact_from_base: the contact frame of the policy's log K (default the board frame).
        record_sink: a :class:`hardware.rig.SinkFactory` (e.g. ``mcap_sink_factory(path)``) to stream
            the rollout (rig state and truth channels, policy frames, events) for Foxglove.
        scorer: reuse a :class:`SceneScorer` (its renderer) across rollouts.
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
    R_cb = board_contact_frame(rig.scene) if R_contact_from_base is None else np.asarray(R_contact_from_base, float)
    z_c = R_cb[2].copy()
    dt = rig.dt
    est = estimator if estimator is not None else WrenchEstimator(rig.fr3)
    rng = np.random.default_rng([int(seed), 0x4011])

    # 1. start posture and the untouched board
    q0 = rig.postures.start + rng.normal(0.0, cfg.start_jitter_rad, 7) if cfg.start_jitter_rad > 0 else rig.postures.start.copy()
    rig.reset_posture(rig.postures.start, q0, seed=int(seed))
    cams = PolicyCameras(rig, cfg.image_size)
    own_scorer = scorer is None
    sc = scorer if scorer is not None else SceneScorer(rig, width=cfg.score_size[1], height=cfg.score_size[0])
    score_start = sc.render()
    wiper = InkWiper(rig)
    hold = LeaderHold(rig.postures.start)
    imp = impedance if impedance is not None else ImpedanceConfig(q_null=rig.postures.null.copy())
    shp = shaping if shaping is not None else ShapingConfig(record=False)
    loop = VariableImpedanceLoop(rig.fr3, imp, shp, SafetyConfig(force_limit=cfg.force_limit),
                                 stiffness_mode=cfg.stiffness_mode)
    s0 = rig.read_state()
    x_start = pose6_from_pose7_one(s0.follower.pose)
    loop.reset(s0.follower.q, k0=k_const, R_base_from_contact=R_cb.T, x_eq=x_start)

    n_hold = int(round(cfg.bias_hold_s / dt))
    n_policy = int(round(duration / dt))
    n_stop = int(round(cfg.stop_hold_s / dt))
    n_max = n_hold + n_policy + n_stop + 1
    f_est = np.zeros((n_max, 6))
    rec_every = max(1, int(round(1.0 / (cfg.record_hz * dt))))
    recorder = _Recorder(n_max // rec_every + 2)
    cmd_t: list[float] = []
    cmd_log_k: list[np.ndarray] = []

    sink = layout = None
    if record_sink is not None:
        sink, layout = _open_sink(rig, record_sink, policy_name, seed, referent, manner, cfg.bias_hold_s + duration)
        sl = layout.slices()
        sample = np.zeros(layout.width)

    def write_sample(k: int, s, tau_f, tau_l, w_true, x_eq, k_app, phase):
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
            sample[sl["truth.ink_remaining"]] = rig.ink_remaining()
        sink.write_state(k * dt, sample)

    # observation state shared with the policy wrapper
    obs_state: dict[str, Any] = {"frozen": None, "n_queries": 0, "cycle": 0, "t_policy0": 0.0}
    strip_frames: list[np.ndarray] = []
    strip_t: list[float] = []
    has_log_k = {"value": None}

    def observe() -> dict:
        k = obs_state["cycle"]
        s = obs_state["s"]

        def on_render(frames, t=k * dt):
            if sink is not None:
                for name, img in frames.items():
                    sink.write_frame(name, t, img)

        images = LazyImages(cams, on_render)
        idx = force_history_indices(np.array([k]), 1.0 / dt)[0]
        hist = f_est[np.minimum(idx, k)].copy()
        if frozen_force:
            if obs_state["frozen"] is None:
                obs_state["frozen"] = hist
            hist = obs_state["frozen"].copy()
        assert hist.shape == (FORCE_HISTORY_LEN, 6)
        state = np.concatenate([s.follower.q, s.follower.dq, pose6_from_pose7_one(s.follower.pose)])
        q_i = obs_state["n_queries"]
        obs_state["n_queries"] += 1
        return {"images": images, "state": state, "force_history": hist, "task": task,
                "t": (k - n_hold) * dt, "query": q_i}

    def chunk_of(obs) -> np.ndarray:
        out = policy_fn(obs)
        x = np.asarray(out["x_eq"], float)
        if x.ndim != 2 or x.shape[1] != 6:
            raise ValueError(f"policy output x_eq: expected shape (H, 6), found {x.shape}")
        lk = out.get("log_k") if isinstance(out, Mapping) else None
        has_log_k["value"] = lk is not None
        lk = np.tile(log_k_const, (x.shape[0], 1)) if lk is None else np.asarray(lk, float)
        if lk.shape != x.shape:
            raise ValueError(f"policy output log_k: expected shape {x.shape}, found {lk.shape}")
        return np.hstack([x, lk])

    runner = PolicyRunner(
        chunk_of,
        SchedulerConfig(action_rate_hz=cfg.action_rate_hz, replan_every=cfg.replan_every, latency_cycles=cfg.latency_cycles),
        TemporalEnsembler(m=cfg.ensemble_m, weighting=cfg.ensemble_weighting),
    )
    runner.reset(np.concatenate([x_start, log_k_const]))
    strip_cycles = sorted({n_hold + min(int(round(f * n_policy)), n_policy - 1) for f in cfg.strip_fractions})

    wall0 = time.perf_counter()
    bias = np.zeros(6)
    bias_acc = np.zeros(6)
    w_true_acc = np.zeros(6)
    w_est = np.zeros(6)
    stop_at: int | None = None
    x_stop = None
    k_end = n_max - 1
    phase_val = int(Phase.HOLD)
    if sink is not None:
        sink.write_event(0.0, "phase", {"phase": "hold", "value": phase_val})
    w_true = np.zeros(6)
    for k in range(n_max - 1):
        s = rig.read_state()
        fq, fdq = s.follower.q, s.follower.dq
        # wrench estimate from the torques measured last cycle
        if k % cfg.estimate_every == 0:
            st = est.estimate(fq[None], fdq[None], s.follower.tau_J[None], bias=bias)
            if k < n_hold:
                bias_acc += st.payload[0]
                w_est = st.session_bias[0]
            else:
                w_est = st.final[0]
        if k == n_hold:  # session bias from the hold, then the estimate is corrected
            bias = bias_acc / max(1, math.ceil(n_hold / cfg.estimate_every))
            w_est = w_est - bias
            phase_val = int(Phase.MOVING)
            if sink is not None:
                sink.write_event(k * dt, "phase", {"phase": "policy", "value": phase_val, "bias": bias.tolist()})
        f_est[k] = w_est
        if k < n_hold:
            x_eq, k_cmd = x_start, k_const
        elif stop_at is None:
            obs_state["cycle"], obs_state["s"] = k, s
            out = runner.tick(observe)
            sp = out.setpoint
            x_eq, k_cmd = sp[:6], np.exp(sp[6:])
            if not out.starved and runner.scheduler.is_step_start(out.cycle):
                cmd_t.append((k - n_hold) * dt)
                cmd_log_k.append(sp[6:].copy())
            if k in strip_cycles:
                strip_frames.append(sc.render(show_arm=True))
                strip_t.append((k - n_hold) * dt)
        else:
            x_eq, k_cmd = x_stop, loop.last.k_applied
        tau = loop.step(fq, fdq, x_eq, k_cmd, f_est=w_est if k >= n_hold else None)
        tau_l = hold.torque(s.leader.q, s.leader.dq)
        rig.send_torques(tau_l, tau)
        rig.step()
        w_true = rig.true_contact_wrench()
        wiper.add(w_true)
        w_true_acc += w_true
        if sink is not None:
            write_sample(k, s, tau, tau_l, w_true, x_eq, loop.last.k_applied, phase_val)
        if (k + 1) % rec_every == 0:
            wt = w_true_acc / rec_every
            w_true_acc[:] = 0.0
            recorder.add((k - n_hold) * dt, math.sqrt(float(w_est[:3] @ w_est[:3])), float(w_est[:3] @ z_c),
                          math.sqrt(float(wt[:3] @ wt[:3])), float(wt[:3] @ z_c), loop.shaper.energy,
                          loop.last.dropped_fraction, loop.last.k_applied)
        if stop_at is None and k >= n_hold and loop.last.stopped:
            stop_at = k
            x_stop = pose6_from_pose7_one(rig.read_state().follower.pose)
            if sink is not None:
                sink.write_event(k * dt, "protective_stop", {"reason": loop.gate.stop_reason or ""})
        if stop_at is not None and k >= stop_at + n_stop:
            k_end = k + 1
            break
        if stop_at is None and k + 1 >= n_hold + n_policy:
            k_end = k + 1
            break
    wall = time.perf_counter() - wall0
    score_end = sc.render()
    ink = sc.score(score_start, score_end, referent)
    if own_scorer:
        sc.close()
    cams.close()
    if sink is not None:
        sink.close(complete=True)

    traces = recorder.arrays()
    traces["f_est_1khz"] = f_est[:k_end].copy()
    traces["cmd_t"] = np.asarray(cmd_t)
    traces["cmd_log_k"] = np.asarray(cmd_log_k).reshape(-1, 6)
    pol = traces["t"] >= 0.0
    for key in ("f_est_norm", "f_est_normal", "f_true_norm", "f_true_normal"):
        traces[key + "_policy"] = traces[key][pol]
    metrics = rollout_metrics({k.replace("_policy", ""): v for k, v in traces.items() if k.endswith("_policy")}
                              | {"cmd_log_k": traces["cmd_log_k"]}, cfg.contact_force)
    # the peak of the estimate at 1 kHz (the protective stop watches every cycle)
    f1 = f_est[n_hold:k_end, :3]
    if f1.shape[0]:
        metrics["peak_est"] = max(metrics["peak_est"], float(np.sqrt((f1 * f1).sum(1)).max()))
    metrics.update({
        "success": bool(ink.success), "removal": ink.removal, "removal_other": ink.removal_other,
        "grid_removal": ink.grid_removal, "grid_removal_other": ink.grid_removal_other,
        "grid_mean_removal": ink.grid_mean_removal, "stopped": stop_at is not None,
        "t_stop": (stop_at - n_hold) * dt if stop_at is not None else float("nan"),
        "duration_s": (k_end - n_hold) * dt, "n_queries": runner.n_queries, "n_starved": runner.n_starved,
        "n_renders": cams.n_renders,
        "policy_log_k": bool(has_log_k["value"]), "bias_norm": float(np.linalg.norm(bias[:3])),
        "realtime_factor": k_end * dt / wall if wall > 0 else float("inf"),
        "tank_min": float(traces["tank"].min()) if traces["tank"].size else float("nan"),
        "dropped_fraction_mean": float(traces["dropped"].mean()) if traces["dropped"].size else 0.0,
    })
    frames = {"score_start": score_start, "score_end": score_end,
              "strip": np.stack(strip_frames) if strip_frames else np.zeros((0, *score_start.shape), np.uint8),
              "strip_t": np.asarray(strip_t)}
    return RolloutResult(policy=policy_name, seed=int(seed), referent=referent, manner=manner,
                         frozen_force=bool(frozen_force), metrics=metrics, traces=traces, ink=ink,
                         stop_reason=loop.gate.stop_reason, frames=frames, wall_s=wall)
