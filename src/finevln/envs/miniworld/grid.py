"""Occupancy grid of a house and geodesic (shortest-path) distances on it.

A cell is free when a disc of radius ``agent_radius + margin`` centred on it touches no wall
segment and no entity's bounding cylinder, which is MiniWorld's own collision rule plus a
margin. Geodesic distances come from Dijkstra on a 16-connected grid (the 8 neighbours plus
the knight moves), whose worst-case overestimate of the Euclidean shortest path is about 2.7%
(the 8-connected octile metric overestimates by up to 8%).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from finevln.datasets.scenes import SceneSpec

AGENT_RADIUS = 0.4  # MiniWorld's agent
_OFFSETS = [(1, 0), (0, 1), (-1, 0), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1),
            (1, 2), (2, 1), (-1, 2), (-2, 1), (1, -2), (2, -1), (-1, -2), (-2, -1)]


def wall_segments(spec: SceneSpec) -> np.ndarray:
    """(N, 2, 2) wall segments in (x, z) with the doorway openings cut out."""
    segs: list[tuple[tuple[float, float], tuple[float, float]]] = []
    for r in spec.rooms:
        # the four walls: (axis the wall runs along, fixed coordinate, lo, hi)
        walls = [("x", r.min_z, r.min_x, r.max_x), ("x", r.max_z, r.min_x, r.max_x),
                 ("z", r.min_x, r.min_z, r.max_z), ("z", r.max_x, r.min_z, r.max_z)]
        for axis, at, lo, hi in walls:
            cuts = sorted(
                (d.lo, d.hi) for d in spec.doorways
                if d.axis == axis and abs(d.at - at) < 1e-6 and r.room_id in (d.room_a, d.room_b)
            )
            start = lo
            for c_lo, c_hi in cuts + [(hi, hi)]:
                if c_lo > start + 1e-9:
                    a, b = (start, at), (c_lo, at)
                    segs.append((a, b) if axis == "x" else ((a[1], a[0]), (b[1], b[0])))
                start = max(start, c_hi)
    return np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2)


def point_segment_distance(points: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(P,) distance from each (x, z) point to the nearest segment."""
    if len(segs) == 0:
        return np.full(len(points), np.inf)
    a, b = segs[:, 0], segs[:, 1]  # (S, 2)
    ab = b - a
    ap = points[:, None, :] - a[None]  # (P, S, 2)
    t = np.clip((ap * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)


@dataclass
class OccupancyGrid:
    """Free-space grid over the house's bounding box. Index ``[ix, iz]``."""

    spec: SceneSpec
    resolution: float
    clearance: float  # agent radius + margin
    origin: np.ndarray  # (2,) x, z of cell (0, 0)'s lower corner
    free: np.ndarray  # (nx, nz) bool
    walls: np.ndarray  # (S, 2, 2) wall segments (x, z), doorways cut out
    obstacles: np.ndarray  # (O, 3) entity discs (x, z, radius) the grid avoids
    _inside: np.ndarray  # (nx, nz) bool, the cell lies in the house (before clearances)

    @classmethod
    def build(cls, spec: SceneSpec, resolution: float = 0.1, agent_radius: float = AGENT_RADIUS,
              margin: float = 0.1, ignore_entities: bool = False) -> "OccupancyGrid":
        if resolution <= 0:
            raise ValueError(f"grid resolution must be > 0, got {resolution}")
        min_x, max_x, min_z, max_z = spec.bounds
        nx = int(math.ceil((max_x - min_x) / resolution))
        nz = int(math.ceil((max_z - min_z) / resolution))
        origin = np.array([min_x, min_z])
        xs = min_x + (np.arange(nx) + 0.5) * resolution
        zs = min_z + (np.arange(nz) + 0.5) * resolution
        px, pz = np.meshgrid(xs, zs, indexing="ij")
        pts = np.stack([px.ravel(), pz.ravel()], axis=1)
        inside = np.zeros(len(pts), dtype=bool)
        for r in spec.rooms:
            inside |= (pts[:, 0] > r.min_x) & (pts[:, 0] < r.max_x) & (pts[:, 1] > r.min_z) & (pts[:, 1] < r.max_z)
        for d in spec.doorways:  # cells straddling a shared wall inside the opening
            c = pts[:, 0] if d.axis == "x" else pts[:, 1]
            o = pts[:, 1] if d.axis == "x" else pts[:, 0]
            inside |= (c > d.lo) & (c < d.hi) & (np.abs(o - d.at) <= resolution)
        clearance = agent_radius + margin
        walls = wall_segments(spec)
        free = inside & (point_segment_distance(pts, walls) >= clearance)
        obstacles = np.zeros((0, 3))
        if not ignore_entities:
            obstacles = np.array([[e.position[0], e.position[2], e.radius] for e in spec.entities]).reshape(-1, 3)
            for x, z, r in obstacles:
                free &= np.hypot(pts[:, 0] - x, pts[:, 1] - z) >= clearance + r
        return cls(spec, resolution, clearance, origin, free.reshape(nx, nz), walls, obstacles, inside.reshape(nx, nz))

    # --- coordinates ------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape  # type: ignore[return-value]

    def cells_of(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ix, iz) cell indices of (N, 2) points (x, z); not bounds-checked."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        return (np.floor((p[:, 0] - self.origin[0]) / self.resolution).astype(int),
                np.floor((p[:, 1] - self.origin[1]) / self.resolution).astype(int))

    def cell_of(self, x: float, z: float) -> tuple[int, int]:
        return int(math.floor((x - self.origin[0]) / self.resolution)), int(math.floor((z - self.origin[1]) / self.resolution))

    def center_of(self, ix: np.ndarray | int, iz: np.ndarray | int) -> np.ndarray:
        return np.stack([self.origin[0] + (np.asarray(ix) + 0.5) * self.resolution,
                         self.origin[1] + (np.asarray(iz) + 0.5) * self.resolution], axis=-1)

    def in_bounds(self, ix: int, iz: int) -> bool:
        return 0 <= ix < self.shape[0] and 0 <= iz < self.shape[1]

    def is_free(self, x: float, z: float) -> bool:
        ix, iz = self.cell_of(x, z)
        return self.in_bounds(ix, iz) and bool(self.free[ix, iz])

    def free_cells(self) -> np.ndarray:
        """(F, 2) centres (x, z) of the free cells."""
        ix, iz = np.nonzero(self.free)
        return self.center_of(ix, iz)

    def segment_free(self, a: np.ndarray, b: np.ndarray) -> bool:
        """The straight segment a -> b (x, z) keeps the grid's clearance from every wall and
        entity (checked geometrically on samples 5 cm apart, so within 2.5 cm, not on cells)."""
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / 0.05)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        p = a[None] * (1 - t) + b[None] * t
        ix, iz = self.cells_of(p)
        inside = (ix >= 0) & (ix < self.shape[0]) & (iz >= 0) & (iz < self.shape[1])
        if not inside.all() or not self._inside[ix, iz].all():
            return False
        if (point_segment_distance(p, self.walls) < self.clearance).any():
            return False
        for e in self.obstacles:
            if (np.hypot(p[:, 0] - e[0], p[:, 1] - e[1]) < self.clearance + e[2]).any():
                return False
        return True

    # --- graph ------------------------------------------------------------------------------
    def _graph(self) -> csr_matrix:
        if getattr(self, "_csr", None) is None:
            nx, nz = self.shape
            idx = np.arange(nx * nz).reshape(nx, nz)
            rows, cols, costs = [], [], []
            f = self.free
            for dx, dz in _OFFSETS:
                # source cells (x, z) with target (x+dx, z+dz) in bounds
                xs = slice(max(0, -dx), nx - max(0, dx))
                zs = slice(max(0, -dz), nz - max(0, dz))
                xt = slice(max(0, dx), nx - max(0, -dx))
                zt = slice(max(0, dz), nz - max(0, -dz))
                ok = f[xs, zs] & f[xt, zt]
                # cells swept by a diagonal or knight move must be free too
                for sx, sz in _swept(dx, dz):
                    xm = slice(max(0, -dx) + sx, nx - max(0, dx) + sx)
                    zm = slice(max(0, -dz) + sz, nz - max(0, dz) + sz)
                    ok &= f[xm, zm]
                rows.append(idx[xs, zs][ok])
                cols.append(idx[xt, zt][ok])
                costs.append(np.full(int(ok.sum()), math.hypot(dx, dz) * self.resolution))
            self._csr = csr_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))), shape=(nx * nz, nx * nz))
        return self._csr

    def nearest_free_cell(self, x: float, z: float, max_radius_m: float = 1.0) -> tuple[int, int] | None:
        ix, iz = self.cell_of(x, z)
        k = int(math.ceil(max_radius_m / self.resolution))
        x0, x1 = max(0, ix - k), min(self.shape[0], ix + k + 1)
        z0, z1 = max(0, iz - k), min(self.shape[1], iz + k + 1)
        if x0 >= x1 or z0 >= z1:
            return None
        sub = self.free[x0:x1, z0:z1]
        if not sub.any():
            return None
        cx, cz = np.nonzero(sub)
        c = self.center_of(cx + x0, cz + z0)
        j = int(np.argmin(np.hypot(c[:, 0] - x, c[:, 1] - z)))
        return int(cx[j] + x0), int(cz[j] + z0)

    def unobstructed(self, p: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the straight segment p -> points[i] crosses no wall (x, z); ``p`` is
        one point (2,) or one per segment (N, 2)."""
        if len(self.walls) == 0 or len(points) == 0:
            return np.ones(len(points), dtype=bool)
        a, b = self.walls[None, :, 0], self.walls[None, :, 1]  # (1, S, 2)
        q = points[:, None, :]  # (N, 1, 2)
        p = np.asarray(p, dtype=np.float64)
        p = p[:, None, :] if p.ndim == 2 else p

        def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
            return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

        d1, d2 = cross(b - a, p - a), cross(b - a, q - a)
        d3, d4 = cross(q - p, a - p), cross(q - p, b - p)
        return ~((d1 * d2 < 0) & (d3 * d4 < 0)).any(axis=1)

    def _window(self, x: float, z: float, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Free cells within ``radius`` of (x, z) that see it: (ix, iz, centres)."""
        ix, iz = self.cell_of(x, z)
        k = int(math.ceil(radius / self.resolution))
        x0, x1 = max(0, ix - k), min(self.shape[0], ix + k + 1)
        z0, z1 = max(0, iz - k), min(self.shape[1], iz + k + 1)
        if x0 >= x1 or z0 >= z1:
            return np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2))
        cx, cz = np.nonzero(self.free[x0:x1, z0:z1])
        cx, cz = cx + x0, cz + z0
        c = self.center_of(cx, cz).reshape(-1, 2)
        p = np.array([x, z])
        keep = (np.hypot(c[:, 0] - x, c[:, 1] - z) <= radius) & self.unobstructed(p, c)
        return cx[keep], cz[keep], c[keep]

    def nearest_free_cell(self, x: float, z: float, max_radius_m: float = 1.0) -> tuple[int, int] | None:
        cx, cz, c = self._window(x, z, max_radius_m)
        if len(cx) == 0:
            return None
        j = int(np.argmin(np.hypot(c[:, 0] - x, c[:, 1] - z)))
        return int(cx[j]), int(cz[j])

    def distance_to_cells(self, points: np.ndarray) -> np.ndarray:
        """(nx, nz) geodesic distance from every cell to the nearest of ``points`` (free cell
        centres, (N, 2)); inf where unreachable."""
        n = self.shape[0] * self.shape[1]
        ix, iz = self.cells_of(points)
        dist = dijkstra(self._graph(), directed=False, indices=ix * self.shape[1] + iz, min_only=True)
        return np.asarray(dist).reshape(self.shape)

    def distance_field(self, x: float, z: float) -> "DistanceField":
        """Geodesic distance from every free cell to the point (x, z): Dijkstra from a virtual
        node joined to the free cells that see the point, weighted by their distance to it."""
        cx, cz, c = self._window(x, z, 0.6)
        if len(cx) == 0:
            cx, cz, c = self._window(x, z, 1.5)
        if len(cx) == 0:
            raise ValueError(f"scene {self.spec.scene_id}: point ({x:.2f}, {z:.2f}) is not near any free cell")
        n = self.shape[0] * self.shape[1]
        base = self._graph()
        w = np.hypot(c[:, 0] - x, c[:, 1] - z)
        src = cx * self.shape[1] + cz
        extra = csr_matrix((w, (np.full(len(src), n), src)), shape=(n + 1, n + 1))
        graph = csr_matrix((base.data, base.indices, np.concatenate([base.indptr, base.indptr[-1:]])), shape=(n + 1, n + 1)) + extra
        dist, pred = dijkstra(graph, directed=False, indices=n, return_predecessors=True)
        return DistanceField(self, np.asarray([x, z], dtype=np.float64), dist[:n].reshape(self.shape), pred[:n], n)


def _swept(dx: int, dz: int) -> list[tuple[int, int]]:
    """Intermediate cells (relative to the source) a move passes through."""
    if abs(dx) + abs(dz) == 1:
        return []
    if abs(dx) == 1 and abs(dz) == 1:
        return [(dx, 0), (0, dz)]
    sx, sz = int(np.sign(dx)), int(np.sign(dz))
    if abs(dx) == 2:
        return [(sx, 0), (sx, sz)]
    return [(0, sz), (sx, sz)]


@dataclass
class DistanceField:
    grid: OccupancyGrid
    target: np.ndarray  # (2,) x, z
    dist: np.ndarray  # (nx, nz) metres, inf where unreachable
    pred: np.ndarray  # (nx * nz,) predecessor towards the target; ``root`` = the target itself
    root: int

    def __call__(self, x: float, z: float) -> float:
        """Geodesic distance from a continuous (x, z) to the target: straight when the target
        is near and in sight, else the best free cell in sight nearby plus the offset to it
        (inf where nothing is reachable)."""
        g = self.grid
        p = np.array([x, z])
        best = float("inf")
        direct = float(np.hypot(*(p - self.target)))
        if direct <= 0.6 and g.unobstructed(p, self.target[None])[0]:
            best = direct
        for radius in (0.3, 1.0):
            cx, cz, c = g._window(x, z, radius)
            if len(cx):
                vals = self.dist[cx, cz] + np.hypot(c[:, 0] - x, c[:, 1] - z)
                best = min(best, float(vals.min()))
            if np.isfinite(best):
                break
        return best

    def path_from(self, x: float, z: float) -> np.ndarray:
        """(K, 2) path from (x, z) over cell centres to the target (shortest on the grid)."""
        g = self.grid
        cx, cz, c = g._window(x, z, 1.0)
        if len(cx):
            vals = self.dist[cx, cz] + np.hypot(c[:, 0] - x, c[:, 1] - z)
            # first hop: prefer cells reachable in a straight line with full clearance (a
            # cell across a doorway can be in sight yet too close to the jamb to pass)
            p = np.array([x, z])
            order = np.argsort(vals)
            j = next((int(i) for i in order[:64] if np.isfinite(vals[i]) and g.segment_free(p, c[i])), int(order[0]))
        if not len(cx) or not np.isfinite(vals[j]):
            raise ValueError(f"scene {g.spec.scene_id}: no path from ({x:.2f}, {z:.2f}) to {self.target.round(2).tolist()}")
        nz = g.shape[1]
        node = int(cx[j]) * nz + int(cz[j])
        nodes = [node]
        while self.pred[node] >= 0 and self.pred[node] != self.root:
            node = int(self.pred[node])
            nodes.append(node)
        arr = np.asarray(nodes)
        return np.concatenate([np.array([[x, z]]), g.center_of(arr // nz, arr % nz), self.target[None]], axis=0)


def smooth_path(grid: OccupancyGrid, path: np.ndarray) -> np.ndarray:
    """String-pulling: from each kept point, go straight to the farthest following point that
    is still reachable in a straight free line (scanning forward, so O(path) checks)."""
    if len(path) <= 2:
        return path.copy()
    out = [path[0]]
    i = 0
    while i < len(path) - 1:
        j = i + 1
        while j + 1 < len(path) and grid.segment_free(path[i], path[j + 1]):
            j += 1
        out.append(path[j])
        i = j
    return np.asarray(out)


def polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0
