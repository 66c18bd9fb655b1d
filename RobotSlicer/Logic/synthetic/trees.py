r"""Synthetic pulmonary vessel trees filling a pair of lung-shaped domains.

Geometry is world mm, LPS (x to the patient's left, y posterior, z superior): the right lung lies at x < 0, the left
lung at x > 0, each with a hilum on its medial face.

Lungs
-----
Each lung is a *tapered ellipsoid* with a flat base (the exhale diaphragm level), a convex set::

    ((x - c_x) / (a_x t(z)))^2 + ((y - c_y) / (a_y t(z)))^2 + ((z - c_z) / a_z)^2 <= 1,    z >= c_z - b a_z,
    t(z) = 1 - tau (z - c_z) / a_z                                                          (narrower apex)

Tree
----
The branching follows the volume-partitioning algorithm of Kitaoka, Takaki & Suki (J. Appl. Physiol. 1999), with the
lung volume represented by ``n`` uniformly distributed sample points (each one carries the same blood flow):

1. a branch starts at ``p0`` (the hilum for the root) and serves a region ``S`` (a set of sample points); it points
   at the centroid ``g`` of ``S`` and has length ``f |g - p0|`` (``f = length_fraction``);
2. at its end ``p1`` the region is cut by the plane through ``p1`` that contains the branch direction and is normal
   to the widest spread of ``S`` across the branch; each half is the region of one child branch starting at ``p1``;
3. a region of fewer than ``2 n_leaf`` points is not cut: the branch is terminal and reaches ``g``.

Radii follow Murray's law with the flow ``Q`` proportional to the number of sample points served,
``r = r_hilum (|S| / n)^{1/3}``, so that ``r_parent^3 = r_child1^3 + r_child2^3`` holds exactly. With
``n_leaf = n (r_terminal / r_hilum)^3`` the terminal branches have radii around ``r_terminal``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..arrays import check_positive
from ..cloud import VesselCloud
from ..errors import InputError


@dataclass(frozen=True)
class Lung:
    """One lung: a tapered ellipsoid with a flat base and a hilum (all mm, LPS).

    Attributes
    ----------
    center : (3,) float
        Centre ``c`` of the ellipsoid.
    semi_axes : (3,) float
        ``(a_x, a_y, a_z)``, positive.
    hilum : (3,) float
        Where the pulmonary artery enters; must lie inside the lung.
    taper : float
        ``tau`` in ``t(z) = 1 - tau (z - c_z) / a_z``, in [0, 0.6] (convex shape).
    base : float
        ``b``: the base plane is ``z = c_z - b a_z``, in (0, 1].
    """

    center: tuple[float, float, float]
    semi_axes: tuple[float, float, float]
    hilum: tuple[float, float, float]
    taper: float = 0.3
    base: float = 0.8

    def __post_init__(self) -> None:
        for value in self.semi_axes:
            check_positive(value, "semi_axes")
        if not 0.0 <= self.taper <= 0.6:
            raise InputError(f"taper: must lie in [0, 0.6] (convex lung), got {self.taper}")
        if not 0.0 < self.base <= 1.0:
            raise InputError(f"base: must lie in (0, 1], got {self.base}")
        if not self.contains(np.asarray(self.hilum, dtype=np.float64)[None])[0]:
            raise InputError(f"hilum: {self.hilum} is not inside the lung")

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of the (N, 3) points (mm, LPS) that lie inside the lung."""
        c = np.asarray(self.center, dtype=np.float64)
        a = np.asarray(self.semi_axes, dtype=np.float64)
        q = (np.asarray(points, dtype=np.float64) - c) / a
        t = 1.0 - self.taper * q[..., 2]
        return ((q[..., 0] / t) ** 2 + (q[..., 1] / t) ** 2 + q[..., 2] ** 2 <= 1.0) & (q[..., 2] >= -self.base)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box ``(lower, upper)`` in mm."""
        c = np.asarray(self.center, dtype=np.float64)
        a = np.asarray(self.semi_axes, dtype=np.float64)
        widest = 1.0 + self.taper * self.base  # t(z) is largest at the base
        half = np.array([a[0] * widest, a[1] * widest, a[2]])
        low = c - half
        low[2] = c[2] - self.base * a[2]
        return low, c + half

    def volume(self, n: int = 200_000, seed: int = 0) -> float:
        """Monte-Carlo estimate of the volume in mm^3."""
        low, high = self.bounds()
        pts = np.random.default_rng(seed).uniform(low, high, size=(n, 3))
        return float(self.contains(pts).mean() * np.prod(high - low))


@dataclass(frozen=True)
class LungPair:
    """The right and left lungs of one chest (mm, LPS)."""

    right: Lung
    left: Lung

    @property
    def lungs(self) -> tuple[Lung, Lung]:
        return (self.right, self.left)

    @classmethod
    def default(cls, scale: float = 1.0) -> LungPair:
        """Adult lungs at exhale, centred on the origin, fitting a 320 x 320 x 302 mm DIR-Lab field of view.

        ``scale`` multiplies every length (``scale=0.3`` gives small lungs for tests).
        """
        s = check_positive(scale, "scale")
        lungs = []
        for side in (-1.0, 1.0):  # right lung at x < 0, left at x > 0
            center = (side * 76.0 * s, 8.0 * s, 10.0 * s)
            axes = (50.0 * s, 75.0 * s, 100.0 * s)
            hilum = (side * 45.0 * s, 14.0 * s, 22.0 * s)
            lungs.append(Lung(center, axes, hilum))
        return cls(lungs[0], lungs[1])

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of the points inside either lung."""
        return self.right.contains(points) | self.left.contains(points)

    def lung_index(self, points: np.ndarray) -> np.ndarray:
        """0 for the right lung, 1 for the left lung, -1 outside both."""
        out = np.full(np.asarray(points).shape[:-1], -1, dtype=np.int64)
        out[self.left.contains(points)] = 1
        out[self.right.contains(points)] = 0
        return out

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lows, highs = zip(*(lung.bounds() for lung in self.lungs), strict=True)
        return np.minimum(*lows), np.maximum(*highs)


def sample_uniform(lung: Lung, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points drawn uniformly inside ``lung`` by rejection sampling, (n, 3) mm."""
    if n < 1:
        raise InputError(f"n: must be >= 1, got {n}")
    low, high = lung.bounds()
    chunks, have = [], 0
    for _ in range(100):
        pts = rng.uniform(low, high, size=(max(2 * (n - have), 1024), 3))
        pts = pts[lung.contains(pts)]
        chunks.append(pts)
        have += len(pts)
        if have >= n:
            return np.concatenate(chunks)[:n]
    raise InputError("lung: the domain is empty (no sample point falls inside it)")


@dataclass
class VesselTree:
    """A binary tree of straight cylindrical branches (mm, LPS).

    Attributes
    ----------
    start, end : (B, 3) float64
        Branch end points; a child starts where its parent ends.
    radius : (B,) float64
        Branch radius in mm (Murray's law between parent and children).
    parent : (B,) int64
        Index of the parent branch, -1 for a root (one per lung, at the hilum).
    lung : (B,) int64
        0 right lung, 1 left lung.
    generation : (B,) int64
        0 for the roots.
    """

    start: np.ndarray
    end: np.ndarray
    radius: np.ndarray
    parent: np.ndarray
    lung: np.ndarray
    generation: np.ndarray
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return self.start.shape[0]

    @property
    def length(self) -> np.ndarray:
        """Branch lengths in mm."""
        return np.linalg.norm(self.end - self.start, axis=1)

    def children_count(self) -> np.ndarray:
        return np.bincount(self.parent[self.parent >= 0], minlength=len(self))

    def bifurcations(self) -> tuple[np.ndarray, np.ndarray]:
        """``(points, branch)``: the end points of the branches that have children, and those branch indices.

        A bifurcation carries the radius of its parent branch, ``radius[branch]``.
        """
        branch = np.flatnonzero(self.children_count() > 0)
        return self.end[branch], branch

    def sample(self, step: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points along every branch, at most ``step`` mm apart (a scalar or one value per branch).

        Branch b contributes ``n_b = ceil(L_b / step_b)`` points at ``t = k / n_b``, ``k = 1..n_b`` (its end point
        included, its start point left to the parent); roots also contribute their start point (the hilum).
        Returns ``(points (M, 3), branch (M,))``.
        """
        n = np.maximum(np.ceil(self.length / step).astype(np.int64), 1)
        branch = np.repeat(np.arange(len(self)), n)
        first = np.cumsum(n) - n
        t = (np.arange(branch.size) - first[branch] + 1) / n[branch]
        points = self.start[branch] + t[:, None] * (self.end - self.start)[branch]
        roots = np.flatnonzero(self.parent < 0)
        return np.concatenate([self.start[roots], points]), np.concatenate([roots, branch])

    def centerline(self, spacing: float = 1.0) -> VesselCloud:
        """The centerline sampled every ``spacing`` mm at most (:meth:`sample`) as a :class:`VesselCloud`.

        Arrays: ``radius`` (mm) and ``arrays["branch"]`` (the branch index), ``arrays["lung"]``.
        """
        points, branch = self.sample(check_positive(spacing, "spacing"))
        return VesselCloud(points, radius=self.radius[branch],
                           arrays={"branch": branch.astype(np.float64), "lung": self.lung[branch].astype(np.float64)})


def _split_normal(pts: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Unit normal of the cutting plane: the widest spread of ``pts`` orthogonal to ``direction``."""
    proj = np.eye(3) - np.outer(direction, direction)
    centred = (pts - pts.mean(axis=0)) @ proj
    _, vectors = np.linalg.eigh(centred.T @ centred)
    return vectors[:, -1]


def grow_tree(lungs: LungPair | None = None, *, hilum_radius: float = 7.0, terminal_radius: float = 0.5,
              points_per_leaf: int = 4, length_fraction: float = 0.45, seed: int = 0) -> VesselTree:
    """Grow one vessel tree per lung from its hilum by volume partitioning (module docstring).

    Parameters
    ----------
    lungs : LungPair
        The domains (default :meth:`LungPair.default`).
    hilum_radius : float
        Radius of the root branch at the hilum, mm (6-8 mm for pulmonary arteries).
    terminal_radius : float
        Typical radius of the terminal branches, mm; must be smaller than ``hilum_radius``.
    points_per_leaf : int
        ``n_leaf``, the smallest flow a terminal branch serves, in sample points. With ``n = n_leaf (r_hilum /
        r_terminal)^3`` sample points per lung it sets the resolution: more points per leaf, finer trees.
    length_fraction : float
        ``f`` in (0, 1): branch length as a fraction of the distance to the centroid of its region.
    seed : int
        Seed of the sample points: the same seed gives the same tree.

    Returns
    -------
    VesselTree
        ``info`` holds the number of sample points per lung and the seed.
    """
    lungs = LungPair.default() if lungs is None else lungs
    r_hilum = check_positive(hilum_radius, "hilum_radius")
    r_term = check_positive(terminal_radius, "terminal_radius")
    if r_term >= r_hilum:
        raise InputError(f"terminal_radius: must be smaller than hilum_radius ({r_term} >= {r_hilum})")
    if int(points_per_leaf) < 1:
        raise InputError(f"points_per_leaf: must be >= 1, got {points_per_leaf}")
    if not 0.0 < length_fraction < 1.0:
        raise InputError(f"length_fraction: must lie in (0, 1), got {length_fraction}")
    n_leaf = int(points_per_leaf)
    n_total = int(round(n_leaf * (r_hilum / r_term) ** 3))
    rng = np.random.default_rng(seed)
    start, end, flow, parent, lung_of, generation = [], [], [], [], [], []
    for index, lung in enumerate(lungs.lungs):
        samples = sample_uniform(lung, n_total, rng)
        # stack of (start point, region sample indices, parent branch, generation)
        stack = [(np.asarray(lung.hilum, dtype=np.float64), np.arange(n_total), -1, 0)]
        while stack:
            p0, region, par, gen = stack.pop()
            pts = samples[region]
            g = pts.mean(axis=0)
            to_centroid = g - p0
            dist = float(np.linalg.norm(to_centroid))
            me = len(start)
            start.append(p0)
            flow.append(region.size)
            parent.append(par)
            lung_of.append(index)
            generation.append(gen)
            if region.size < 2 * n_leaf or dist < 1e-6:
                end.append(g)
                continue
            direction = to_centroid / dist
            p1 = p0 + length_fraction * to_centroid
            end.append(p1)
            side = (pts - p1) @ _split_normal(pts, direction)
            cut = 0.0 if min((side > 0).sum(), (side <= 0).sum()) >= region.size // 4 else float(np.median(side))
            for half in (region[side > cut], region[side <= cut]):
                if half.size:
                    stack.append((p1, half, me, gen + 1))
    flow_arr = np.asarray(flow, dtype=np.float64)
    return VesselTree(
        start=np.asarray(start), end=np.asarray(end),
        radius=r_hilum * np.cbrt(flow_arr / n_total),
        parent=np.asarray(parent, dtype=np.int64), lung=np.asarray(lung_of, dtype=np.int64),
        generation=np.asarray(generation, dtype=np.int64),
        info={"samples_per_lung": n_total, "points_per_leaf": n_leaf, "seed": int(seed),
              "hilum_radius_mm": r_hilum, "terminal_radius_mm": r_term},
    )
