"""Maze layouts of the point mazes (REFERENCE §1.1) and everything derived from them.

A layout is a string of rows separated by "/", row 0 = lowest y (row index grows with +y,
column index with +x); `B` wall, `R` start (free), `E` empty (free). Every cell is
`CELL = 4` units; cell (i, j) is centred at (4j − x_r, 4i − y_r), where (x_r, y_r) is the start
cell's centre, so the start is the origin.

Derived here, once, in numpy (static model facts, never traced):

- `wall_cells`: one axis-aligned rectangle per wall cell — the ground truth of "free space";
- `is_free(xy)`: jit/vmap-safe membership test of the free space (optionally with a margin);
- `wall_lines`: the faces of wall cells that border free cells, pushed out by half a cell plus
  the agent radius — the lines of the reference env's manual collision check;
- `mjx_walls`: the same free space as MuJoCo geometry that is cheap for MJX: the outer ring of
  wall cells as 4 inward-facing planes and the inner wall cells merged into few boxes.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

__all__ = [
    "CELL",
    "LAYOUTS",
    "MazeLayout",
    "U_MAZE",
    "N_MAZE",
    "SPIRAL_MAZE",
    "WallLines",
    "MjxWalls",
    "OnMaze",
]

CELL = 4.0

# REFERENCE §1.1, verbatim (row 0 = lowest y).
U_MAZE = "BBBBB / BREEB / BBBEB / BEEEB / BBBBB"
N_MAZE = "BBBBB / BREEB / BBBEB / BEEEB / BEBBB / BEEEB / BBBBB"
SPIRAL_MAZE = "BBBBBBB / BEEEEEB / BEBBBBB / BEBREEB / BEBBBEB / BEEEEEB / BBBBBBB"

LAYOUTS = {"U": U_MAZE, "N": N_MAZE, "Spiral": SPIRAL_MAZE}

# The 4 neighbours as (di, dj) = (Δrow, Δcol) = (Δy, Δx) directions.
_NEIGHBOURS = ((0, 1), (0, -1), (1, 0), (-1, 0))


@dataclasses.dataclass(frozen=True)
class WallLines:
    """Directed wall lines of the manual collision check, L of them.

    centre: [L, 2] midpoint; normal: [L, 2] unit normal pointing into free space;
    tangent: [L, 2] unit direction along the line; half_length: scalar.
    A point p is on the free side of line l iff (p − centre_l)·normal_l ≥ 0.
    """

    centre: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    half_length: float


@dataclasses.dataclass(frozen=True)
class MjxWalls:
    """Wall geometry for the MJX model.

    planes: [4, 2, 2] — (point on the plane (x, y), inward unit normal (x, y)) for the outer walls;
    boxes: [K, 4] — merged inner wall rectangles (xmin, ymin, xmax, ymax);
    interior: (xmin, ymin, xmax, ymax) of the rectangle bounded by the planes.
    """

    planes: np.ndarray
    boxes: np.ndarray
    interior: tuple[float, float, float, float]


@dataclasses.dataclass(frozen=True)
class MazeLayout:
    """A parsed maze layout. `rows[i][j]` is the cell at row i (y) and column j (x)."""

    rows: tuple[str, ...]

    @classmethod
    def parse(cls, layout: str) -> MazeLayout:
        rows = tuple(r.strip() for r in layout.split("/"))
        if not rows or any(len(r) != len(rows[0]) for r in rows) or not rows[0]:
            raise ValueError(f"layout {layout!r}: rows must be non-empty and of equal length")
        bad = {c for r in rows for c in r} - {"B", "R", "E"}
        if bad:
            raise ValueError(f"layout {layout!r}: unknown cell characters {sorted(bad)}")
        if sum(r.count("R") for r in rows) != 1:
            raise ValueError(f"layout {layout!r}: needs exactly one start cell 'R'")
        return cls(rows)

    # ---- cells ----------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return len(self.rows), len(self.rows[0])

    @property
    def start_cell(self) -> tuple[int, int]:
        for i, r in enumerate(self.rows):
            if "R" in r:
                return i, r.index("R")
        raise AssertionError("parse() guarantees a start cell")

    def cell_centre(self, i: int, j: int) -> tuple[float, float]:
        """World (x, y) of the centre of cell (row i, col j)."""
        i0, j0 = self.start_cell
        return CELL * (j - j0), CELL * (i - i0)

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """xy: [..., 2] → integer (row, col) [..., 2] of the containing cell (may be outside)."""
        i0, j0 = self.start_cell
        xy = np.asarray(xy, np.float64)
        col = np.floor((xy[..., 0] + CELL / 2) / CELL).astype(int) + j0
        row = np.floor((xy[..., 1] + CELL / 2) / CELL).astype(int) + i0
        return np.stack([row, col], axis=-1)

    def is_wall_cell(self, i: int, j: int) -> bool:
        """Cells outside the grid count as walls."""
        h, w = self.shape
        return not (0 <= i < h and 0 <= j < w) or self.rows[i][j] == "B"

    @property
    def wall_cells(self) -> np.ndarray:
        """[W, 4] (xmin, ymin, xmax, ymax) of every wall cell."""
        h, w = self.shape
        out = []
        for i in range(h):
            for j in range(w):
                if self.rows[i][j] == "B":
                    cx, cy = self.cell_centre(i, j)
                    out.append((cx - CELL / 2, cy - CELL / 2, cx + CELL / 2, cy + CELL / 2))
        return np.asarray(out, np.float32).reshape(-1, 4)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the whole grid (walls included)."""
        h, w = self.shape
        x0, y0 = self.cell_centre(0, 0)
        x1, y1 = self.cell_centre(h - 1, w - 1)
        return x0 - CELL / 2, y0 - CELL / 2, x1 + CELL / 2, y1 + CELL / 2

    # ---- free space ---------------------------------------------------------------------
    def is_free(self, xy: jnp.ndarray, margin: float = 0.0) -> jnp.ndarray:
        """True where the point xy is in free space at least `margin` away (per axis, i.e. in
        the max-norm) from every wall cell. Points outside the grid are not free.

        xy: [..., 2] → bool [...]. Pure jnp: safe under jit/vmap.
        """
        xy = jnp.asarray(xy, jnp.float32)
        if xy.shape[-1:] != (2,):
            raise ValueError(f"is_free: xy shape {xy.shape} must end in 2")
        x, y = xy[..., 0, None], xy[..., 1, None]  # [..., 1]
        cells = self.wall_cells
        walls = jnp.asarray(cells).reshape((1,) * (xy.ndim - 1) + cells.shape)  # [..., W, 4]
        # Closed boxes: the seam between two adjacent wall cells is wall, not free space.
        inside_wall = (
            (x >= walls[..., 0] - margin)
            & (x <= walls[..., 2] + margin)
            & (y >= walls[..., 1] - margin)
            & (y <= walls[..., 3] + margin)
        )
        ex0, ey0, ex1, ey1 = self.extent
        in_grid = (
            (xy[..., 0] >= ex0) & (xy[..., 0] <= ex1) & (xy[..., 1] >= ey0) & (xy[..., 1] <= ey1)
        )
        return in_grid & ~jnp.any(inside_wall, axis=-1)

    # ---- manual collision lines ---------------------------------------------------------
    def wall_lines(self, radius: float) -> WallLines:
        """Faces of wall cells that border free cells, pushed out by CELL/2 + radius; each line
        spans the pushed-out square's side (half-length CELL/2 + radius)."""
        h, w = self.shape
        off = CELL / 2 + radius
        centres, normals, tangents = [], [], []
        for i in range(h):
            for j in range(w):
                if self.rows[i][j] != "B":
                    continue
                cx, cy = self.cell_centre(i, j)
                for di, dj in _NEIGHBOURS:
                    if self.is_wall_cell(i + di, j + dj):
                        continue
                    n = (float(dj), float(di))
                    centres.append((cx + off * n[0], cy + off * n[1]))
                    normals.append(n)
                    tangents.append((-n[1], n[0]))
        return WallLines(
            centre=np.asarray(centres, np.float32),
            normal=np.asarray(normals, np.float32),
            tangent=np.asarray(tangents, np.float32),
            half_length=off,
        )

    # ---- MJX geometry -------------------------------------------------------------------
    def mjx_walls(self) -> MjxWalls:
        """Outer ring → 4 planes; inner wall cells → merged boxes (row runs, then identical runs
        of consecutive rows merged). Requires the outer ring to be all walls."""
        h, w = self.shape
        ring = [(i, j) for i in range(h) for j in range(w) if i in (0, h - 1) or j in (0, w - 1)]
        if h < 3 or w < 3 or any(self.rows[i][j] != "B" for i, j in ring):
            raise ValueError(f"layout {'/'.join(self.rows)}: the outer ring must be all walls")
        # Horizontal runs of inner wall cells per row: (row, j_first, j_last).
        runs = []
        for i in range(1, h - 1):
            j = 1
            while j < w - 1:
                if self.rows[i][j] == "B":
                    j1 = j
                    while j1 + 1 < w - 1 and self.rows[i][j1 + 1] == "B":
                        j1 += 1
                    runs.append((i, j, j1))
                    j = j1 + 1
                else:
                    j += 1
        rects = []  # [i_first, i_last, j_first, j_last]
        for i, j0, j1 in runs:
            for r in rects:
                if r[1] == i - 1 and r[2] == j0 and r[3] == j1:
                    r[1] = i
                    break
            else:
                rects.append([i, i, j0, j1])
        boxes = []
        for i0, i1, j0, j1 in rects:
            xa, ya = self.cell_centre(i0, j0)
            xb, yb = self.cell_centre(i1, j1)
            boxes.append((xa - CELL / 2, ya - CELL / 2, xb + CELL / 2, yb + CELL / 2))
        ix0, iy0 = self.cell_centre(1, 1)
        ix1, iy1 = self.cell_centre(h - 2, w - 2)
        interior = (ix0 - CELL / 2, iy0 - CELL / 2, ix1 + CELL / 2, iy1 + CELL / 2)
        planes = np.asarray(
            [
                [[interior[0], 0.0], [1.0, 0.0]],  # west wall, faces +x
                [[interior[2], 0.0], [-1.0, 0.0]],  # east wall, faces −x
                [[0.0, interior[1]], [0.0, 1.0]],  # south wall, faces +y
                [[0.0, interior[3]], [0.0, -1.0]],  # north wall, faces −y
            ],
            np.float32,
        )
        return MjxWalls(
            planes=planes,
            boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
            interior=tuple(float(v) for v in interior),
        )


class OnMaze:
    """What an env on a `MazeLayout` (its `layout`) answers about its free space: the point
    mazes and the ant's U maze share it, and with it the maps, the free-space curricula and the
    corridor probes."""

    layout: MazeLayout

    def is_free(self, xy: jnp.ndarray, margin: float = 0.0) -> jnp.ndarray:
        """xy: [..., 2] → bool [...]: in free space, ≥ margin (max-norm) from every wall."""
        return self.layout.is_free(xy, margin)
