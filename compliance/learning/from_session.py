"""Build a learning episode (30 Hz frames) from a recorded demonstration, its labels and wrench estimate."""

from __future__ import annotations

import numpy as np

from compliance.control.rotations import pose6_from_pose7
from compliance.identification.labels import ComplianceLabels
from compliance.learning.episode import CAMERAS, FORCE_HISTORY_LEN, EpisodeFrames
from compliance.session import Phase

FORCE_HISTORY_S = 0.5


def force_history_indices(frame_index: np.ndarray, fs: float, *, history_s: float = FORCE_HISTORY_S,
                          n: int = FORCE_HISTORY_LEN) -> np.ndarray:
    """1 kHz sample indices (M, n) of the trailing ``history_s`` window ending at each frame, oldest first.

    The window's n samples are evenly spaced and end exactly at the frame's sample; indices before
    the recording start repeat sample 0 (the still hold, so the history is the resting wrench).
    """
    span = history_s * fs
    offsets = np.rint(np.linspace(-span + span / n, 0.0, n)).astype(np.int64)
    return np.clip(np.asarray(frame_index, np.int64)[:, None] + offsets[None, :], 0, None)


def nearest_frames(camera_t: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index (M,) of the camera frame nearest each time in ``t`` (M,)."""
    camera_t = np.asarray(camera_t, float)
    if camera_t.size == 0:
        raise ValueError("camera stream: expected at least one frame, found none")
    j = np.clip(np.searchsorted(camera_t, t), 1, camera_t.size - 1) if camera_t.size > 1 else np.zeros(len(t), int)
    if camera_t.size > 1:
        j = np.where(np.abs(camera_t[j - 1] - t) <= np.abs(camera_t[j] - t), j - 1, j)
    return j


def _between_hold_and_retract(phase: np.ndarray) -> np.ndarray:
    """(M,) bool: from the first sample past the leading HOLD run to the last before the trailing
    RETRACT run (all True when there is neither)."""
    keep = np.ones(phase.size, bool)
    moving = np.flatnonzero(phase != int(Phase.HOLD))
    keep[: moving[0] if moving.size else phase.size] = False
    active = np.flatnonzero(phase != int(Phase.RETRACT))
    keep[(active[-1] + 1 if active.size else 0):] = False
    return keep


def episode_from_session(recording, labels: ComplianceLabels, wrench: np.ndarray, *,
                         max_frame_offset_s: float = 0.02, trim_hold_and_retract: bool = False) -> EpisodeFrames:
    """One :class:`EpisodeFrames` per label time of a demonstration.

    ``recording`` a demonstration ``SessionRecording`` with cameras ``scene`` and ``wrist``;
    ``labels`` its :class:`ComplianceLabels` (30 Hz); ``wrench`` (N, 6) its final estimated wrench
    (base frame). ``trim_hold_and_retract``: leave out the frames of the initial still hold and of
    the final retract (by the recorded phase), so that the episode runs from motion onset to the end
    of wiping. Raises when a camera is missing or a label has no frame within
    ``max_frame_offset_s``.
    """
    spec = recording.spec
    missing = [c for c in CAMERAS if c not in recording.cameras or not recording.cameras[c].jpeg]
    if missing:
        raise ValueError(f"session {spec.session_id}: cameras {missing} not recorded; record demonstrations "
                         "with cameras on to build a dataset")
    wrench = np.asarray(wrench, float)
    if wrench.shape != (recording.n_samples, 6):
        raise ValueError(f"wrench: expected shape ({recording.n_samples}, 6), found {wrench.shape}")
    idx_all = np.asarray(labels.frame_index, np.int64)
    t_all = recording.t[idx_all]
    # Labels past the first or last camera frame (the window tail) are dropped; a gap inside is an error.
    covered = np.ones(len(t_all), bool)
    for cam in CAMERAS:
        ct = recording.cameras[cam].t
        covered &= (t_all >= ct[0] - max_frame_offset_s) & (t_all <= ct[-1] + max_frame_offset_s)
    if trim_hold_and_retract:
        phase = np.rint(recording["phase"][idx_all, 0]).astype(int)
        covered &= _between_hold_and_retract(phase)
    keep = np.flatnonzero(covered)
    if keep.size == 0:
        raise ValueError(f"session {spec.session_id}: no label time lies within the camera streams")
    sel = slice(int(keep[0]), int(keep[-1]) + 1)
    idx = idx_all[sel]
    t = t_all[sel]
    images = {}
    for cam in CAMERAS:
        stream = recording.cameras[cam]
        j = nearest_frames(stream.t, t)
        worst = float(np.max(np.abs(stream.t[j] - t))) if len(t) else 0.0
        if worst > max_frame_offset_s:
            raise ValueError(f"session {spec.session_id}: camera {cam!r} has no frame within "
                             f"{max_frame_offset_s * 1e3:.0f} ms of a label (worst {worst * 1e3:.1f} ms)")
        decoded = {k: stream.decode(int(k)) for k in np.unique(j)}
        images[cam] = np.stack([decoded[int(k)] for k in j]).astype(np.uint8)
    fs = 1.0 / float(np.median(np.diff(recording.t)))
    x_f = pose6_from_pose7(recording["follower.pose"][idx])
    state = np.hstack([recording["follower.q"][idx], recording["follower.dq"][idx], x_f]).astype(np.float32)
    history = wrench[force_history_indices(idx, fs)].astype(np.float32)
    fps = 30.0
    return EpisodeFrames(
        session_id=spec.session_id, operator=spec.operator, manner=spec.manner, referent=spec.referent,
        timestamp=np.arange(len(idx), dtype=np.float64) / fps, images=images, state=state,
        force_history=history, x_eq=pose6_from_pose7(recording["leader.pose"][idx]).astype(np.float32),
        log_k=labels.log_k[sel].astype(np.float32), log_k_mask=labels.mask[sel].astype(bool), fps=fps,
        extras={"contact_R_base": labels.contact_R_base.tolist()},
    )
