"""Figures as PNG bytes (matplotlib, headless). Each function takes plain arrays."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence

import numpy as np

AXES = ("x", "y", "z", "rx", "ry", "rz")
FORCE_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
PHASE_COLOURS = {0: "#dddddd", 1: "#e8f1fb", 2: "#fdf2d9", 3: "#fbe0e0", 4: "#e2f5e2", 5: "#eeeeee"}
PHASE_NAMES = {0: "hold", 1: "approach", 2: "pre-contact", 3: "contact", 4: "wiping", 5: "retract"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig, dpi: int = 110) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    _plt().close(fig)
    return buf.getvalue()


def _shade_phases(ax, t: np.ndarray, phase: np.ndarray | None) -> None:
    if phase is None or len(t) == 0:
        return
    ph = np.rint(phase).astype(int)
    edges = np.flatnonzero(np.diff(ph)) + 1
    starts = np.r_[0, edges]
    stops = np.r_[edges, len(ph)]
    for a, b in zip(starts, stops):
        ax.axvspan(t[a], t[b - 1], color=PHASE_COLOURS.get(int(ph[a]), "#ffffff"), lw=0, zorder=0)


def stiffness_traces(t: np.ndarray, log_k: np.ndarray, mask: np.ndarray, *, t_phase: np.ndarray | None = None,
                     phase: np.ndarray | None = None, title: str = "") -> bytes:
    """K(t) per axis (log scale), masked-out labels faint, phases shaded."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for row, (ax, idx, unit) in enumerate(zip(axes, (range(3), range(3, 6)), ("N/m", "N m/rad"))):
        if t_phase is not None:
            _shade_phases(ax, t_phase, phase)
        for i in idx:
            k = np.exp(log_k[:, i])
            line, = ax.plot(t, np.where(mask[:, i], k, np.nan), lw=1.6, label=f"K_{AXES[i]}")
            ax.plot(t, k, lw=0.6, alpha=0.25, color=line.get_color())
        ax.set_yscale("log")
        ax.set_ylabel(f"stiffness ({unit})")
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(title or "extracted stiffness (solid: identifiable, faint: masked out)")
    if phase is not None:
        from matplotlib.patches import Patch

        present = sorted({int(p) for p in np.unique(np.rint(phase))} & set(PHASE_NAMES))
        fig.legend(handles=[Patch(color=PHASE_COLOURS[p], label=PHASE_NAMES[p]) for p in present],
                   loc="lower center", ncol=len(present), fontsize=8, frameon=False, bbox_to_anchor=(0.5, -0.02))
    return _png(fig)


def mask_coverage_by_manner(coverage: Mapping[str, np.ndarray]) -> bytes:
    """Grouped bars: per-axis mask coverage within contact, one group per manner."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    names = list(coverage)
    width = 0.8 / max(len(names), 1)
    x = np.arange(6)
    for j, name in enumerate(names):
        ax.bar(x + (j - (len(names) - 1) / 2) * width, 100 * np.asarray(coverage[name]), width, label=name)
    ax.set_xticks(x, [f"K_{a}" for a in AXES])
    ax.set_ylabel("coverage within contact (%)")
    ax.set_ylim(0, 100)
    ax.legend()
    ax.set_title("identifiability mask coverage")
    return _png(fig)


def noise_floor_bars(rms_raw: np.ndarray, rms_corrected: np.ndarray, used_corrected: np.ndarray) -> bytes:
    """Raw vs bias-corrected free-space RMS per axis; hatched where the raw value is the floor."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    x = np.arange(6)
    ax.bar(x - 0.2, rms_raw, 0.4, label="raw (session bias only)", color="#9aa9c2")
    bars = ax.bar(x + 0.2, rms_corrected, 0.4, label="+ RFF bias model", color="#3a6fb0")
    for b, used in zip(bars, used_corrected):
        if not used:
            b.set_hatch("//")
    ax.set_xticks(x, [f"{a} ({'N' if i < 3 else 'N m'})" for i, a in enumerate(FORCE_AXES)])
    ax.set_ylabel("held-out free-space RMS")
    ax.legend()
    ax.set_title("sensorless wrench noise floor (hatched: bias model did not help, raw used)")
    return _png(fig)


def estimated_vs_true_force(t: np.ndarray, stages: Mapping[str, np.ndarray], truth: np.ndarray | None,
                            *, axes: Sequence[int] = (0, 1, 2), phase: np.ndarray | None = None,
                            title: str = "") -> bytes:
    """Force components over time: each estimation stage against the simulator's true wrench."""
    plt = _plt()
    fig, axs = plt.subplots(len(axes), 1, figsize=(9, 2.2 * len(axes)), sharex=True)
    axs = np.atleast_1d(axs)
    for ax, i in zip(axs, axes):
        _shade_phases(ax, t, phase)
        for name, w in stages.items():
            ax.plot(t, w[:, i], lw=0.8, label=name)
        if truth is not None:
            ax.plot(t, truth[:, i], lw=1.2, color="k", ls="--", label="true")
        ax.set_ylabel(f"{FORCE_AXES[i]} (N)")
    axs[0].legend(loc="upper right", fontsize=7, ncol=5)
    axs[0].set_title(title or "estimated vs true contact wrench")
    axs[-1].set_xlabel("time (s)")
    return _png(fig)


def grouped_bars(values: Mapping[str, Sequence[float]], labels: Sequence[str], *, ylabel: str,
                 title: str, log: bool = False) -> bytes:
    """Generic grouped bar chart: ``values[group]`` has one value per label."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(labels) + 2), 3.5))
    groups = list(values)
    width = 0.8 / max(len(groups), 1)
    x = np.arange(len(labels))
    for j, g in enumerate(groups):
        ax.bar(x + (j - (len(groups) - 1) / 2) * width, values[g], width, label=g)
    ax.set_xticks(x, labels)
    if log:
        ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    return _png(fig)


def board_distance_traces(traces: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray, str]]], *,
                          near_cm: float = 1.0) -> bytes:
    """One panel per policy: the TCP's distance to the board plane (cm) over the policy phase of
    each rollout (``traces[policy]`` a list of (t (N,), distance (N,), manner)), coloured by manner."""
    plt = _plt()
    names = list(traces)
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 1.5 + 1.3 * len(names)), sharex=True, squeeze=False)
    colours = {"normally": "#3a6fb0", "firmly": "#c0392b"}
    for ax, name in zip(axes[:, 0], names, strict=True):
        seen = set()
        for t, d, manner in traces[name]:
            ax.plot(t, d, lw=0.8, alpha=0.7, color=colours.get(manner),
                    label=manner if manner not in seen else None)
            seen.add(manner)
        ax.axhline(near_cm, color="0.5", lw=0.8, ls="--")
        ax.set_ylabel("cm")
        ax.set_title(name, fontsize=9, loc="left")
    axes[0, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("policy time (s)")
    fig.suptitle("TCP distance to the board plane (dashed: at the board)")
    return _png(fig)


def board_paths(paths: Mapping[str, Mapping[str, Sequence[np.ndarray]]],
                demonstrations: Mapping[str, Sequence[np.ndarray]]) -> bytes:
    """Where the pad wiped: a row per policy, a column per instruction cell, the in-plane TCP
    positions at the board (contact x, y, cm) of each rollout (``paths[policy][cell]`` a list of
    (M, 2) arrays) over those of the cell's demonstrations (``demonstrations[cell]``, grey)."""
    plt = _plt()
    names = list(paths)
    cells = sorted({c for p in paths.values() for c in p} | set(demonstrations))
    fig, axes = plt.subplots(len(names), len(cells), figsize=(2.8 * len(cells) + 0.6, 0.8 + 1.05 * len(names)),
                             sharex="col", sharey=True, squeeze=False)
    for i, name in enumerate(names):
        for j, cell in enumerate(cells):
            ax = axes[i, j]
            for d in demonstrations.get(cell, ()):
                d = np.asarray(d, float).reshape(-1, 2)
                ax.plot(d[:, 0], d[:, 1], ".", ms=1.0, color="0.75", zorder=1)
            for k, p in enumerate(paths[name].get(cell, ())):
                p = np.asarray(p, float).reshape(-1, 2)
                ax.plot(p[:, 0], p[:, 1], lw=0.7, alpha=0.8, color=f"C{k % 10}", zorder=2)
            ax.set_aspect("equal", adjustable="box")
            if i == 0:
                ax.set_title(cell, fontsize=9)
            if j == 0:
                ax.set_ylabel(f"{name}\ny (cm)", fontsize=8)
            if i == len(names) - 1:
                ax.set_xlabel("x (cm)", fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle("TCP at the board in the contact plane: rollouts (colour) over the cell's demonstrations (grey)",
                 fontsize=10)
    return _png(fig, dpi=85)  # a 7 x 4 grid of dense traces: a lower resolution keeps the PNG small


def validation_loss_curves(curves: Mapping[str, Sequence[Sequence[float]]], *, title: str = "") -> bytes:
    """Validation loss against training step: ``curves[name]`` a list of (step, loss)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.4))
    for name, c in curves.items():
        c = np.asarray(c, float).reshape(-1, 2)
        if c.shape[0]:
            ax.plot(c[:, 0], c[:, 1], lw=1.2, marker=".", ms=3, label=name)
    ax.set_xlabel("training step")
    ax.set_ylabel("validation loss")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title(title or "validation loss (held-out episodes)")
    return _png(fig)


def replay_force(t: np.ndarray, demonstrated: np.ndarray, replayed: np.ndarray, *, title: str = "") -> bytes:
    """Normal contact force of a demonstration and of its label replay through the controller."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 3))
    ax.plot(t, demonstrated, lw=1.0, label="demonstrated")
    ax.plot(t, replayed, lw=1.0, label="replayed (x_eq = leader, K = labels)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("normal force (N)")
    ax.legend()
    ax.set_title(title or "label replay")
    return _png(fig)


def force_traces_by_manner(traces: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]], *, title: str = "",
                           ylabel: str = "estimated normal force (N)") -> bytes:
    """Force over time per manner: ``traces[manner]`` is a list of (t (N,), f (N,)) per rollout."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 3.2))
    colours = {"normally": "#3a6fb0", "firmly": "#c0392b"}
    for manner, runs in traces.items():
        for j, (t, f) in enumerate(runs):
            ax.plot(t, f, lw=0.8, alpha=0.7, color=colours.get(manner), label=manner if j == 0 else None)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.legend()
    ax.set_title(title or "contact force by manner")
    return _png(fig)


def values_by_manner(values: Mapping[str, Mapping[str, Sequence[float]]], *, ylabel: str, title: str = "",
                     log: bool = False) -> bytes:
    """One column of points per (group, manner): ``values[group][manner]`` a list of per-rollout values,
    with the group's mean (geometric if ``log``) as a bar."""
    plt = _plt()
    groups = list(values)
    fig, ax = plt.subplots(figsize=(max(5, 1.4 * len(groups) + 2), 3.4))
    colours = {"normally": "#3a6fb0", "firmly": "#c0392b"}
    rng = np.random.default_rng(0)
    for gi, g in enumerate(groups):
        for mi, manner in enumerate(("normally", "firmly")):
            v = np.asarray(values[g].get(manner, []), float)
            v = v[np.isfinite(v) & ((v > 0) if log else True)]
            x = gi + (mi - 0.5) * 0.35
            if v.size:
                ax.scatter(x + rng.uniform(-0.06, 0.06, v.size), v, s=14, color=colours[manner], alpha=0.8,
                           label=manner if gi == 0 else None)
                centre = float(np.exp(np.log(v).mean())) if log else float(v.mean())
                ax.hlines(centre, x - 0.13, x + 0.13, color=colours[manner], lw=2)
    ax.set_xticks(range(len(groups)), groups)
    if log:
        ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.legend()
    ax.set_title(title)
    return _png(fig)


def video_strip(frames: np.ndarray, times: Sequence[float] | None = None, *, rows: Sequence[str] | None = None,
                title: str = "") -> bytes:
    """PNG grid of frames (R, C, H, W, 3) or (C, H, W, 3) uint8: one row per rollout, one column per phase."""
    plt = _plt()
    f = np.asarray(frames)
    if f.ndim == 4:
        f = f[None]
    if f.ndim != 5 or f.shape[-1] != 3:
        raise ValueError(f"frames: expected (R, C, H, W, 3) or (C, H, W, 3), found {f.shape}")
    r, c = f.shape[:2]
    fig, axs = plt.subplots(r, c, figsize=(2.2 * c, 1.8 * r), squeeze=False)
    for i in range(r):
        for j in range(c):
            ax = axs[i, j]
            ax.imshow(f[i, j])
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0 and times is not None:
                ax.set_title(f"t = {times[j]:.1f} s", fontsize=8)
            if j == 0 and rows is not None:
                ax.set_ylabel(rows[i], fontsize=8)
    if title:
        fig.suptitle(title)
    return _png(fig)


def probe_stiffness_traces(t: np.ndarray, k_commanded: np.ndarray, k_applied: np.ndarray, k_realized: np.ndarray,
                           *, title: str = "") -> bytes:
    """Stiffness probe, one panel per axis (log scale): commanded, applied after shaping, realized estimate.

    ``t`` (M,) s; the stiffness arrays (M, 6) [N/m x3, N m/rad x3]; NaN in ``k_realized`` leaves a gap.
    """
    plt = _plt()
    fig, axs = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
    for i in range(6):
        ax = axs[i % 3, i // 3]
        ax.plot(t, k_commanded[:, i], lw=1.0, color="#9aa9c2", label="commanded")
        ax.plot(t, k_applied[:, i], lw=1.4, color="#3a6fb0", label="applied (shaped)")
        ax.plot(t, k_realized[:, i], lw=1.2, color="#c0392b", label="realized (w / d)")
        ax.set_yscale("log")
        ax.set_ylabel(f"K_{AXES[i]} ({'N/m' if i < 3 else 'N m/rad'})")
    axs[0, 0].legend(loc="upper right", fontsize=7)
    for ax in axs[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(title or "stiffness probe")
    return _png(fig)


def tank_energy_trace(t: np.ndarray, energy: np.ndarray, vetoed: np.ndarray | None = None, *,
                      e_max: float | None = None, title: str = "") -> bytes:
    """Energy-tank level (J) over time ``t`` (M,); ticks where ``vetoed`` (M, 6) refused an increase."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 2.8))
    ax.plot(t, energy, lw=1.2, color="#3a6fb0", label="tank energy")
    if e_max is not None:
        ax.axhline(e_max, color="k", ls="--", lw=0.8, label="E_max")
    if vetoed is not None:
        v = np.asarray(vetoed, dtype=bool).any(axis=1)
        if v.any():
            ax.plot(t[v], np.asarray(energy)[v], "|", color="#c0392b", ms=8, label="veto")
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("energy (J)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "energy tank")
    return _png(fig)


def labels_vs_sources(label: np.ndarray, sources: Mapping[str, np.ndarray], manners: Sequence[str | None], *,
                      title: str = "") -> bytes:
    """Per-axis scatter of per-episode label K against each reference stiffness (one row per source,
    e.g. hand, series), log-log with the identity line; ``label`` and each source (E, 6), coloured by
    ``manners`` (E,)."""
    plt = _plt()
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    label = np.asarray(label, float)
    names = list(sources)
    fig, axes = plt.subplots(len(names), 6, figsize=(17, 2.9 * len(names)), squeeze=False)
    colours = {"firmly": "#c0392b", "normally": "#2e6fb0"}
    man = np.asarray([m if m in colours else "other" for m in manners], dtype=object)
    for r, name in enumerate(names):
        ref = np.asarray(sources[name], float)
        for i in range(6):
            ax = axes[r, i]
            ok = np.isfinite(label[:, i]) & np.isfinite(ref[:, i]) & (label[:, i] > 0) & (ref[:, i] > 0)
            for m in ("normally", "firmly", "other"):
                sel = ok & (man == m)
                if sel.any():
                    ax.scatter(ref[sel, i], label[sel, i], s=18, color=colours.get(m, "#777777"), label=m)
            if ok.any():
                lo = min(ref[ok, i].min(), label[ok, i].min()) / 1.3
                hi = max(ref[ok, i].max(), label[ok, i].max()) * 1.3
                ax.plot([lo, hi], [lo, hi], color="#999999", lw=0.8, ls="--", zorder=0)
                ax.set_xscale("log")
                ax.set_yscale("log")
                ax.set_xlim(lo, hi)
                ax.set_ylim(lo, hi)
                for axis in (ax.xaxis, ax.yaxis):  # 1-2-5 labels: matplotlib's minor log labels overlap
                    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
                    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
                    axis.set_minor_formatter(NullFormatter())
            unit = "N/m" if i < 3 else "N m/rad"
            ax.set_xlabel(f"{name} K_{AXES[i]} ({unit})", fontsize=8)
            if i == 0:
                ax.set_ylabel("label K (per episode)", fontsize=8)
            ax.tick_params(labelsize=7)
    handles, names_l = axes[0, 0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, names_l, loc="upper right", fontsize=8)
    fig.suptitle(title or "per-episode label stiffness vs the operator's hand and the series hand + coupling "
                 "(dashed: identity)")
    fig.tight_layout()
    return _png(fig)
