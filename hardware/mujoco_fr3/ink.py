"""Ink on the whiteboard: a grid of cells per mark, removed where the eraser wipes with force.

Wiping model (Preston-like, as for abrasive wear): under the pad, the ink left in a cell decays
with the normal force times the distance slid, ``ink *= exp(-rate * F_n * ds)``. No force (the
pad lifted) or no sliding removes nothing. The grid is drawn as small non-colliding geoms whose
colour blends from the ink colour to the board's white as the ink goes.
"""

from __future__ import annotations

import numpy as np

BOARD_RGB = np.array([0.97, 0.97, 0.96])


class InkBoard:
    """Ink state of every mark; cells are the board-coordinate centres of the mark grid.

    ``cells_uv`` maps mark name -> (nv, nu, 2) cell centres (m); ``rgba`` mark -> ink colour.
    """

    def __init__(
        self,
        cells_uv: dict[str, np.ndarray],
        rgba: dict[str, tuple[float, float, float, float]],
        pad_size: tuple[float, float],
        rate: float = 0.5,
        min_force: float = 0.5,
    ) -> None:
        if rate <= 0:
            raise ValueError(f"rate: expected > 0 per (N m), found {rate}")
        self.names = tuple(cells_uv)
        self.cells = {k: np.asarray(v, dtype=float).reshape(-1, 2) for k, v in cells_uv.items()}
        self.shapes = {k: np.asarray(v).shape[:2] for k, v in cells_uv.items()}
        self.rgba = {k: np.asarray(rgba[k], dtype=float) for k in self.names}
        self.half = 0.5 * np.asarray(pad_size, dtype=float)
        self.rate = rate
        self.min_force = min_force
        self.ink = {k: np.ones(len(v)) for k, v in self.cells.items()}
        self._last_uv: np.ndarray | None = None
        # Bounding boxes to skip marks the pad cannot touch, as floats (u_lo, v_lo, u_hi, v_hi).
        r = float(np.hypot(*self.half))
        self._bbox = {k: (*(c.min(axis=0) - r).tolist(), *(c.max(axis=0) + r).tolist()) for k, c in self.cells.items()}
        self._half = tuple(self.half.tolist())

    def reset(self) -> None:
        for k in self.names:
            self.ink[k][:] = 1.0
        self._last_uv = None

    def remaining(self) -> np.ndarray:
        """Fraction of ink left per mark, in ``self.names`` order."""
        return np.array([self.ink[k].mean() for k in self.names])

    def wipe(self, pad_uv: np.ndarray, pad_axis_uv: np.ndarray, normal_force: float) -> list[str]:
        """Apply one update: pad centre ``pad_uv`` (2,) m, pad short-axis direction (2,) in the
        board plane, normal force (N). Returns the names of marks whose ink changed."""
        pad_uv = np.asarray(pad_uv, dtype=float)
        last = self._last_uv
        self._last_uv = pad_uv.copy()
        if last is None or normal_force < self.min_force:
            return []
        # Scalars as Python floats; np.hypot/np.exp kept (libm/numpy results, same bits as before).
        u, v = pad_uv.tolist()
        lu, lv = last.tolist()
        ds = float(np.hypot(u - lu, v - lv))
        if ds <= 0.0:
            return []
        a0, a1 = np.asarray(pad_axis_uv, dtype=float).tolist()
        h = np.hypot(a0, a1)
        a0, a1 = float(a0 / h), float(a1 / h)
        a = np.array([a0, a1])
        b = np.array([-a1, a0])
        h0, h1 = self._half
        changed = []
        factor = np.exp(-self.rate * normal_force * ds)
        for k in self.names:
            u_lo, v_lo, u_hi, v_hi = self._bbox[k]
            if u < u_lo or v < v_lo or u > u_hi or v > v_hi:
                continue
            d = self.cells[k] - pad_uv
            under = np.abs(np.dot(d, a)) <= h0
            under &= np.abs(np.dot(d, b)) <= h1
            if under.any():
                ink = self.ink[k]
                np.multiply(ink, factor, out=ink, where=under)
                changed.append(k)
        return changed

    def colors(self, name: str) -> np.ndarray:
        """RGBA (n_cells, 4) of mark ``name`` for its current ink."""
        ink = self.ink[name][:, None]
        rgb = BOARD_RGB + ink * (self.rgba[name][:3] - BOARD_RGB)
        return np.concatenate([rgb, np.ones((len(ink), 1))], axis=1)


class BoardInk:
    """The ink of a built scene: the :class:`InkBoard` state, the colours of its geoms, and the
    eraser pad that wipes it (pad centre and short axis from the follower TCP body).

    ``geoms`` maps mark name -> ink geom ids (any shape); ``base_R_board`` (3, 3) and
    ``board_center`` (3,) m place the board; ``pad_yaw_deg`` turns the pad about the TCP z axis.
    """

    def __init__(self, state: InkBoard, geom_rgba: np.ndarray, geoms: dict[str, np.ndarray], tcp_body: int,
                 base_R_board: np.ndarray, board_center: np.ndarray, pad_yaw_deg: float) -> None:
        self.state = state
        self._rgba = geom_rgba  # the model's geom_rgba, written in place
        self._geoms = {k: np.asarray(v).ravel() for k, v in geoms.items()}
        self._tcp = tcp_body
        self._R = np.asarray(base_R_board, dtype=float)
        self._c = np.asarray(board_center, dtype=float)
        self._R_uv = self._R[:, :2]
        yaw = np.deg2rad(pad_yaw_deg)
        self._pad_x = np.array([np.cos(yaw), np.sin(yaw), 0.0])

    def _check(self, mark: str) -> None:
        if mark not in self.state.ink:
            raise ValueError(f"mark: expected one of {list(self.state.names)}, found {mark!r}")

    def recolour(self, names) -> None:
        """Write the current ink colours of marks ``names`` into their geoms."""
        for k in names:
            self._rgba[self._geoms[k]] = self.state.colors(k)

    def reset(self) -> None:
        self.state.reset()
        self.recolour(self.state.names)

    def cells(self, mark: str) -> np.ndarray:
        """Ink fraction (n_cells,) left in each cell of ``mark`` (a copy)."""
        self._check(mark)
        return self.state.ink[mark].copy()

    def set_cells(self, mark: str, fraction: np.ndarray | float) -> None:
        """Set ``mark``'s cells (scalar or (n_cells,) in [0, 1]) and their colours."""
        self._check(mark)
        f = np.broadcast_to(np.asarray(fraction, dtype=float), self.state.ink[mark].shape)
        if not np.all((f >= 0.0) & (f <= 1.0)):
            raise ValueError(f"fraction: expected ink fractions in [0, 1] for {mark!r}, found {fraction!r}")
        self.state.ink[mark][:] = f
        self.recolour((mark,))

    def wipe(self, xpos: np.ndarray, xmat: np.ndarray, normal_force: float) -> bool:
        """One ink update from the simulator's body poses (``data.xpos`` (nbody, 3), ``data.xmat``
        (nbody, 9)) with the pad pressing with ``normal_force`` (N). Returns whether any ink changed."""
        b = self._tcp
        R = self._R
        # np.dot: the BLAS calls of ``@`` (same bits) at less overhead
        uvw = np.dot(xpos[b] - self._c, R)
        axis_uv = np.dot(np.dot(xmat[b].reshape(3, 3), self._pad_x), self._R_uv)
        if uvw[2] > 0.01:  # not at the board: only remember where the pad is
            normal_force = 0.0
        changed = self.state.wipe(uvw[:2], axis_uv, normal_force)
        if changed:
            self.recolour(changed)
        return bool(changed)
