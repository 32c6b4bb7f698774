"""What the labels mean: per-episode stiffness, the manner signal, pooled wrench error, and the labels
against the two stiffnesses that the simulator knows (the operator's hand and the coupling).

Per-episode stiffness (one definition, used everywhere): the geometric mean over an episode's
masked-in labels of one axis, ``exp(mean log k)``; NaN where the axis has none.

Labels against the sources of compliance. The label fits ``f = k e + d e_dot`` with ``e = x_leader
- x_follower``: between the leader and the follower sits the joint-space coupling ``K_q`` whose
Cartesian stiffness at the follower TCP is ``K_c = (J K_q^-1 J^T)^-1``; before the leader sits the
operator's hand ``K_h`` (simulator truth, board axes). Seen from the operator's intended pose the
two are in series, ``K_s = (K_h^-1 + K_c^-1)^-1 = K_h (K_h + K_c)^-1 K_c`` (defined for a singular
``K_h`` too). All are expressed in the labels' contact frame and compared axis by axis on their
diagonals, sampled at the label times and selected by the same mask as the labels.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from compliance.identification.benchmark import AXES
from compliance.identification.contact_frame import rotate_wrench
from compliance.identification.stats import contrast
from compliance.identification.wrench import STAGES, WrenchStages, stage_rmse
from compliance.session import MANNERS, Phase

__all__ = [
    "CONTACT_PHASES", "EpisodeSources", "SOURCES", "compare_sources", "contact_coverage", "contact_noise_floor",
    "coupling_stiffness", "episode_sources", "episode_stiffness", "hand_stiffness_matrix", "in_phases",
    "label_force_median", "manner_signal",
    "pooled_stage_rmse", "rotate_stiffness", "series_stiffness", "tcp_jacobians",
]

#: Phases in which the eraser is meant to touch the board.
CONTACT_PHASES = (int(Phase.CONTACT), int(Phase.WIPING))
#: Reference stiffnesses a label is compared with (``EpisodeSources`` fields besides ``label``).
SOURCES = ("hand", "coupling", "series")


def _arr(name: str, x, ndim: int, last: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != ndim or a.shape[a.ndim - len(last):] != last:
        raise ValueError(f"{name}: expected {ndim}-D with trailing shape {last}, found {a.shape}")
    return a


# -- per-episode summaries ---------------------------------------------------------------------------

def episode_stiffness(log_k, mask) -> np.ndarray:
    """Per-episode stiffness (6,): ``exp(mean log k)`` over the masked-in labels of each axis, NaN
    where an axis has none. ``log_k`` (M, 6) ln(N/m | N m/rad), ``mask`` (M, 6) bool."""
    lk = _arr("log_k", log_k, 2, (6,))
    m = np.asarray(mask, dtype=bool)
    if m.shape != lk.shape:
        raise ValueError(f"mask: expected shape {lk.shape} like log_k, found {m.shape}")
    n = m.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(m, lk, 0.0).sum(0) / n
    return np.where(n > 0, np.exp(mean), np.nan)


def in_phases(phase, index=None, phases: Sequence[int] = CONTACT_PHASES) -> np.ndarray:
    """Bool mask: the recording's phase channel ``phase`` (N,) or (N, 1) is one of ``phases`` at
    the 1 kHz samples ``index`` (M,) (e.g. labels' ``frame_index``), or at every sample (N,)."""
    ph = np.rint(np.asarray(phase, dtype=float).reshape(len(phase), -1)[:, 0]).astype(int)
    if index is not None:
        idx = np.asarray(index, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= ph.size):
            raise ValueError(f"index: expected sample indices in [0, {ph.size}), found [{idx.min()}, {idx.max()}]")
        ph = ph[idx]
    return np.isin(ph, np.asarray(phases, dtype=int))


def contact_coverage(mask, in_contact) -> np.ndarray:
    """Fraction (6,) of the in-contact labels (``in_contact`` (M,) bool) kept by ``mask`` (M, 6);
    NaN when no label is in contact."""
    m = np.asarray(mask, dtype=bool)
    sel = np.asarray(in_contact, dtype=bool)
    if m.ndim != 2 or m.shape[1] != 6 or sel.shape != (m.shape[0],):
        raise ValueError(f"mask, in_contact: expected (M, 6) and (M,), found {m.shape} and {sel.shape}")
    return m[sel].mean(0) if sel.any() else np.full(6, np.nan)


def manner_signal(episode_k, manners: Sequence[str]) -> list[dict]:
    """Firmly vs normally per axis over episodes: one row per axis with ``n_firmly``, ``n_normally``,
    ``gmean_firmly``, ``gmean_normally`` (N/m | N m/rad), ``cohens_d`` and ``mann_whitney_p`` on the
    log of the per-episode stiffness (:func:`episode_stiffness`), NaN where undefined.
    ``episode_k`` (E, 6); ``manners`` (E,) each in :data:`compliance.session.MANNERS` or None."""
    k = _arr("episode_k", episode_k, 2, (6,))
    man = np.asarray(list(manners), dtype=object)
    if man.shape != (k.shape[0],):
        raise ValueError(f"manners: expected {k.shape[0]} values like episode_k, found {man.shape}")
    bad = sorted({str(m) for m in man if m is not None and m not in MANNERS})
    if bad:
        raise ValueError(f"manners: expected values in {MANNERS}, found {bad}")
    rows = []
    for i, a in enumerate(AXES):
        ok = np.isfinite(k[:, i])
        c = contrast(k[ok & (man == "firmly"), i], k[ok & (man == "normally"), i], log=True)
        rows.append({"axis": a, "n_firmly": c["n_firmly"], "n_normally": c["n_normally"],
                     "gmean_firmly": c["firmly"], "gmean_normally": c["normally"],
                     "cohens_d": c["d"], "mann_whitney_p": c["p"]})
    return rows


def pooled_stage_rmse(items: Iterable[tuple[WrenchStages, np.ndarray, np.ndarray]]) -> dict[str, np.ndarray] | None:
    """Per-axis RMSE (6,) of every wrench stage against the truth, pooled over sessions (every
    selected sample weighs the same). ``items``: ``(stages, truth (N, 6), select (N,) bool)`` per
    session. None when no sample is selected."""
    total = {s: np.zeros(6) for s in STAGES}
    n = 0
    for stages, truth, select in items:
        sel = np.asarray(select, dtype=bool)
        k = int(sel.sum())
        if k == 0:
            continue
        for s, r in stage_rmse(stages, truth, sel).items():
            total[s] += k * r ** 2
        n += k
    return {s: np.sqrt(v / n) for s, v in total.items()} if n else None


def label_force_median(items: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """Median |f_i| (6,) over the masked-in labels of each axis, pooled over sessions, in the contact
    frame (N, N m); NaN where no label is kept. ``items``: ``(mask (M, 6), contact_R_base (3, 3),
    wrench (M, 6) base frame at the label samples)`` per session."""
    mags: list[list[np.ndarray]] = [[] for _ in range(6)]
    for mask, contact_R_base, wrench in items:
        f = rotate_wrench(contact_R_base, wrench)
        m = np.asarray(mask, dtype=bool)
        if m.shape != f.shape:
            raise ValueError(f"mask: expected shape {f.shape} like the wrench, found {m.shape}")
        for i in range(6):
            mags[i].append(np.abs(f[m[:, i], i]))
    out = np.full(6, np.nan)
    for i, parts in enumerate(mags):
        v = np.concatenate(parts) if parts else np.zeros(0)
        if v.size:
            out[i] = float(np.median(v))
    return out


def contact_noise_floor(sigma) -> np.ndarray:
    """A noise floor (6,) for contact-frame axes from the base-frame one ``sigma`` (6,): the contact
    axes mix the base axes, so each block takes its largest value."""
    s = np.asarray(sigma, dtype=float).reshape(-1)
    if s.shape != (6,):
        raise ValueError(f"sigma: expected 6 values (N x3, N m x3), found {s.shape}")
    return np.r_[np.full(3, s[:3].max()), np.full(3, s[3:].max())]


# -- stiffness matrices ------------------------------------------------------------------------------

def tcp_jacobians(model, q) -> np.ndarray:
    """TCP Jacobians (M, 6, 7), rows [v; w] in the base frame, of ``model``
    (:class:`compliance.robot_model.Fr3Model`) at joint positions ``q`` (M, 7) rad."""
    q = _arr("q", q, 2, (7,))
    return np.stack([model.tcp_jacobian(qi) for qi in q]) if len(q) else np.zeros((0, 6, 7))


def coupling_stiffness(jacobian, k_q) -> np.ndarray:
    """Cartesian stiffness (M, 6, 6) of a joint-space spring ``K_q`` (7,) N m/rad at a TCP with
    Jacobians ``jacobian`` (M, 6, 7): ``(J K_q^-1 J^T)^-1`` (N/m, N/rad, N m/m, N m/rad blocks;
    base frame if ``J`` is). Raises where ``J`` loses rank (a singular pose)."""
    J = _arr("jacobian", jacobian, 3, (6, 7))
    k = np.asarray(k_q, dtype=float).reshape(-1)
    if k.shape != (7,) or np.any(~np.isfinite(k)) or np.any(k <= 0):
        raise ValueError(f"k_q: expected 7 positive joint stiffnesses (N m/rad), found {k_q}")
    C = np.einsum("mij,j,mkj->mik", J, 1.0 / k, J)  # Cartesian compliance J K^-1 J^T
    try:
        return np.linalg.inv(C)
    except np.linalg.LinAlgError as exc:
        raise ValueError("jacobian: J K_q^-1 J^T is singular (TCP Jacobian below rank 6)") from exc


def rotate_stiffness(K, a_R_b) -> np.ndarray:
    """Stiffness matrices (M, 6, 6) given in frame b, expressed in frame a: ``R6 K R6^T`` with
    ``R6 = diag(a_R_b, a_R_b)`` (a_R_b maps b coordinates into a)."""
    K = _arr("K", K, 3, (6, 6))
    R = _arr("a_R_b", a_R_b, 2, (3, 3))
    R6 = np.zeros((6, 6))
    R6[:3, :3] = R6[3:, 3:] = R
    return R6 @ K @ R6.T


def hand_stiffness_matrix(k_board, contact_R_board) -> np.ndarray:
    """The hand's stiffness (M, 6, 6) in the contact frame from its diagonal ``k_board`` (M, 6) on
    board axes ``[u, v, n, ru, rv, rn]`` (N/m x3, N m/rad x3)."""
    k = _arr("k_board", k_board, 2, (6,))
    if np.any(k < 0) or np.any(~np.isfinite(k)):
        raise ValueError("k_board: expected finite non-negative stiffnesses")
    return rotate_stiffness(np.einsum("mi,ij->mij", k, np.eye(6)), contact_R_board)


def series_stiffness(K_a, K_b) -> np.ndarray:
    """Two springs in series (M, 6, 6): ``K_a (K_a + K_b)^-1 K_b``, i.e. ``(K_a^-1 + K_b^-1)^-1``
    where both are invertible, and 0 along directions where either is 0."""
    A = _arr("K_a", K_a, 3, (6, 6))
    B = _arr("K_b", K_b, 3, (6, 6))
    if A.shape != B.shape:
        raise ValueError(f"K_a, K_b: expected equal shapes, found {A.shape} and {B.shape}")
    return A @ np.linalg.solve(A + B, B)


# -- labels against the sources ----------------------------------------------------------------------

@dataclass(frozen=True)
class EpisodeSources:
    """One episode's stiffness per contact axis (6,): the labels' (:func:`episode_stiffness`) and
    the geometric means of the hand, coupling and series diagonals over the same masked labels."""

    label: np.ndarray
    hand: np.ndarray
    coupling: np.ndarray
    series: np.ndarray


def _masked_gmean(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):  # a zero reference stiffness gives -inf, hence 0
        return episode_stiffness(np.log(values), mask)


def episode_sources(log_k, mask, contact_R_base, *, hand_k_board, base_R_board, jacobian, k_q) -> EpisodeSources:
    """Labels of one episode against hand, coupling and series stiffness at the label times.

    ``log_k``, ``mask`` (M, 6) the labels (contact frame); ``contact_R_base`` (3, 3) their frame;
    ``hand_k_board`` (M, 6) the hand stiffness (board axes) at the label samples; ``base_R_board``
    (3, 3); ``jacobian`` (M, 6, 7) the follower TCP Jacobians (base frame) at the label samples;
    ``k_q`` (7,) the coupling's joint stiffness (N m/rad)."""
    lk = _arr("log_k", log_k, 2, (6,))
    m = np.asarray(mask, dtype=bool)
    hk = _arr("hand_k_board", hand_k_board, 2, (6,))
    J = _arr("jacobian", jacobian, 3, (6, 7))
    if m.shape != lk.shape or hk.shape != lk.shape or J.shape[0] != lk.shape[0]:
        raise ValueError(f"mask, hand_k_board, jacobian: expected {lk.shape[0]} label rows, found "
                         f"{m.shape}, {hk.shape}, {J.shape}")
    contact_R_base = _arr("contact_R_base", contact_R_base, 2, (3, 3))
    K_h = hand_stiffness_matrix(hk, contact_R_base @ _arr("base_R_board", base_R_board, 2, (3, 3)))
    K_c = rotate_stiffness(coupling_stiffness(J, k_q), contact_R_base)
    K_s = series_stiffness(K_h, K_c)
    diag = lambda K: np.diagonal(K, axis1=1, axis2=2)  # noqa: E731
    return EpisodeSources(label=episode_stiffness(lk, m), hand=_masked_gmean(diag(K_h), m),
                          coupling=_masked_gmean(diag(K_c), m), series=_masked_gmean(diag(K_s), m))


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def _slope(x: np.ndarray, y: np.ndarray) -> float:
    if x.size < 3 or np.ptp(x) == 0:
        return float("nan")
    return float(np.polyfit(x, y, 1)[0])


def _within(x: np.ndarray, groups: np.ndarray) -> np.ndarray:
    out = x.copy()
    for g in set(groups.tolist()):
        sel = groups == g
        out[sel] -= x[sel].mean()
    return out


def compare_sources(episodes: Sequence[EpisodeSources], groups: Sequence | None = None) -> list[dict]:
    """Per axis over episodes: which stiffness the labels follow.

    One row per axis: ``n`` episodes with a finite positive label and references; geometric means
    over episodes of ``label``, ``hand``, ``coupling``, ``series``; for each source ``corr_<s>``
    (Pearson correlation over episodes of the log per-episode values, NaN under 3 episodes or
    without spread), ``slope_<s>`` (least-squares slope of log label on log source: 1 when the
    labels follow the source one to one, 0 when they ignore it) and ``ratio_<s>`` (geometric mean
    over episodes of label / source). With ``groups`` (E,) (e.g. the manner of each episode) also
    ``corr_<s>_within``: the correlation after removing each group's mean log, i.e. whether the
    labels follow the source beyond what the groups share (NaN without 2 residual degrees of freedom)."""
    if not episodes:
        raise ValueError("episodes: expected at least one EpisodeSources, found none")
    arrays = {f: np.stack([np.asarray(getattr(e, f), float).reshape(6) for e in episodes])
              for f in ("label", *SOURCES)}
    grp = None
    if groups is not None:
        grp = np.asarray([str(g) for g in groups], dtype=object)
        if grp.shape != (len(episodes),):
            raise ValueError(f"groups: expected {len(episodes)} values like episodes, found {grp.shape}")
    rows = []
    for i, a in enumerate(AXES):
        cols = {f: v[:, i] for f, v in arrays.items()}
        ok = np.all([np.isfinite(c) & (c > 0) for c in cols.values()], axis=0)
        logs = {f: np.log(c[ok]) for f, c in cols.items()}
        row: dict = {"axis": a, "n": int(ok.sum())}
        for f, lv in logs.items():
            row[f] = float(np.exp(lv.mean())) if lv.size else float("nan")
        for s in SOURCES:
            row[f"corr_{s}"] = _pearson(logs[s], logs["label"])
            row[f"slope_{s}"] = _slope(logs[s], logs["label"])
            row[f"ratio_{s}"] = float(np.exp((logs["label"] - logs[s]).mean())) if ok.any() else float("nan")
            if grp is not None:
                g = grp[ok]
                enough = ok.sum() - len(set(g.tolist())) >= 2
                row[f"corr_{s}_within"] = (_pearson(_within(logs[s], g), _within(logs["label"], g)) if enough
                                           else float("nan"))
        rows.append(row)
    return rows
