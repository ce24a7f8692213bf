"""Body shapes: one small class per kind, each with its level, volume, inertia and samples.

A shape's ``size`` is its parameter vector (see :class:`autoragdoll.pipeline.results.Body`).
The fitting operations (:meth:`Shape.initial_size`, :meth:`Shape.cut`, :meth:`Shape.grow`)
are defined for the kinds bodies are fitted as (ellipsoid, capsule, box); a sphere only
ever results from a capsule with no cylinder left (:meth:`Capsule.finish`).
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from autoragdoll.pipeline.results import F64, I64, SHAPE_KINDS, ShapeKind

EPS = 1e-12
# Deterministic surface directions per body (see surface_points).
SURFACE_SAMPLES = 700
# A capsule whose half-height is at most this share of its radius is a sphere.
SPHERE_SHARE = 1e-3
# Volume samples (see lattice_draws): dimensions of the low-discrepancy sequence (three for
# the unit ball, three more for a capsule's or box's own numbers).
LATTICE_DIMS = 6
# A point of level <= 1 lies within its body's reach; inside() computes levels only for the
# points within the reach grown by this share (far above the rounding of the distances).
REACH_SLACK = 1e-9


def _unit_surface(n: int) -> F64:
    """(n, 3) deterministic, evenly spread unit-sphere directions (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    y = 1.0 - 2.0 * i / n
    t = math.pi * (1.0 + math.sqrt(5.0)) * i
    rr = np.sqrt(1.0 - y * y)
    return np.stack([rr * np.cos(t), y, rr * np.sin(t)], axis=1)


_SPHERE = _unit_surface(SURFACE_SAMPLES)
_SPHERE_CAP = np.where(_SPHERE[:, 1:2] >= 0, 1.0, -1.0)  # a capsule's cap of each direction
_SPHERE_RING = np.maximum(np.hypot(_SPHERE[:, 0], _SPHERE[:, 2]), EPS)[:, None]  # ring radius
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)


def row_norms(v: F64) -> F64:
    """Lengths of the rows of (n, 3) v: np.linalg.norm(v, axis=1), the same sums in the same
    order, without its slow reduction over a short axis."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return np.asarray(np.sqrt(x * x + y * y + z * z), np.float64)


def vector_norm(v: F64) -> float:
    """np.linalg.norm(v) of a vector, the same number (the square root of its ravelled dot
    product with itself) without its overhead."""
    flat = np.asarray(v, np.float64).ravel(order="K")
    return math.sqrt(float(flat.dot(flat)))


def cross3(a: F64, b: F64) -> F64:
    """np.cross of two 3-vectors, the same products and differences, without its overhead."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def quantiles(x: F64, qs: tuple[float, ...]) -> list[float]:
    """np.quantile(x, q) for each q of a 1-D float array (numpy's default linear method):
    the same numbers by the same arithmetic, without its overhead (about 0.1 ms a call)."""
    x = np.asarray(x, np.float64)
    n = len(x)
    if n == 0:
        return [float(np.quantile(x, q)) for q in qs]  # numpy's own error
    cuts = []
    for q in qs:
        v = (n - 1) * q
        if v >= n - 1:  # numpy takes the last value, its gamma measured from index -1
            cuts.append((v, n - 1, n - 1, v + 1.0))
        elif v < 0:
            cuts.append((v, 0, 0, v))
        else:
            lo = math.floor(v)
            cuts.append((v, lo, lo + 1, v - lo))
    part = np.partition(x, sorted({k for _, lo, hi, _ in cuts for k in (lo, hi)} | {n - 1}))
    if math.isnan(part[-1]):
        return [math.nan] * len(qs)
    out = []
    for _, lo, hi, t in cuts:
        a, b = float(part[lo]), float(part[hi])
        diff = b - a
        out.append(b - diff * (1.0 - t) if t >= 0.5 else a + diff * t)
    return out


def quantile(x: F64, q: float) -> float:
    """np.quantile(x, q), the same number (see :func:`quantiles`)."""
    return quantiles(x, (q,))[0]


def _unit_ball(n: int, rng: np.random.Generator) -> F64:
    """(n, 3) points uniform in the unit ball (standard_normal: the numbers rng.normal
    gives, a little faster)."""
    return _to_ball(*_ball_draws(n, rng))


def _ball_draws(n: int, rng: np.random.Generator) -> tuple[F64, F64]:
    """The random numbers of n unit-ball points: (n, 3) normal directions, n radii."""
    return rng.standard_normal((n, 3)), rng.random(n)


def _to_ball(normal: F64, radii: F64) -> F64:
    """Unit-ball points of :func:`_ball_draws` (``normal`` scaled in place)."""
    normal *= (radii ** (1.0 / 3.0) / row_norms(normal))[:, None]
    return normal


def _kronecker(n: int, d: int) -> F64:
    """(n, d) points of the R_d Kronecker sequence in the unit cube (frac(0.5 + k alpha),
    k = 1..n, alpha the powers of the inverse of the root of x^(d+1) = x + 1): evenly spread
    in every dimension and every projection. Products, sums and quotients only (no pow), so
    every IEEE machine computes the same points."""
    g = 2.0
    for _ in range(64):  # Newton's iteration, converged well before its end
        power = 1.0
        for _ in range(d):
            power *= g  # g^d
        g -= (power * g - g - 1.0) / ((d + 1) * power - 1.0)
    alpha = np.cumprod(np.full(d, 1.0 / g))  # (1/g)^1 .. (1/g)^d, multiplied in turn
    k = np.arange(1, n + 1, dtype=np.float64)[:, None]
    return np.asarray((0.5 + k * alpha) % 1.0, np.float64)


@functools.cache
def _lattice(n: int) -> F64:
    """(n, LATTICE_DIMS) points of the Kronecker sequence whose first three coordinates,
    mapped to [-1, 1]^3, lie in the unit ball (the first n such), mapped so; read-only."""
    m = 2 * n + 64
    while True:
        u = _kronecker(m, LATTICE_DIMS)
        ball = u[:, :3] * 2.0 - 1.0
        x, y, z = ball[:, 0], ball[:, 1], ball[:, 2]
        keep = x * x + y * y + z * z <= 1.0
        if int(keep.sum()) >= n:
            out: F64 = np.concatenate([ball, u[:, 3:]], axis=1)[keep][:n]
            out.setflags(write=False)
            return out
        m *= 2


class Shape(ABC):
    """A solid body shape centred at its local origin. Subclasses set ``kind`` and define
    every abstract method."""

    kind: ClassVar[ShapeKind]

    @abstractmethod
    def level(self, size: F64, q: F64) -> F64:
        """Scale s at which each local point q (n, 3) lies on the surface scaled by s.

        A point is inside the body when its level is <= 1 and inside the body grown by g
        when its level is <= 1 + g (uniform scaling about the centre).
        """

    @abstractmethod
    def volume(self, size: F64) -> float:
        """Volume (m^3 for sizes in metres)."""

    @abstractmethod
    def principal_inertia(self, size: F64, mass: float) -> F64:
        """(3,) principal moments of the solid of the given mass about its centre, local axes."""

    @abstractmethod
    def support(self, size: F64, d: F64) -> float:
        """Half-width along local unit direction d (centre to tangent plane)."""

    @abstractmethod
    def surface_points(self, size: F64) -> F64:
        """(k, 3) points on the surface, local frame."""

    def sample_inside(self, size: F64, n: int, rng: np.random.Generator) -> F64:
        """(n, 3) points uniformly distributed inside, local frame."""
        return self.place(size, self.draws(n, rng))

    def draws(self, n: int, rng: np.random.Generator) -> tuple[F64, ...]:
        """The random numbers :meth:`place` makes n samples of, drawn from ``rng``: n points
        in the unit ball (the same stream for every shape kind)."""
        return (_unit_ball(n, rng),)

    def lattice_draws(self, n: int) -> tuple[F64, ...]:
        """The numbers :meth:`place` makes n volume samples of, as :meth:`draws` gives them,
        from a fixed low-discrepancy set (:func:`_lattice`) instead of random numbers:
        Monte Carlo volume and overlap estimates converge faster and are deterministic."""
        return (_lattice(n)[:, :3],)

    @abstractmethod
    def place(self, size: F64, draws: tuple[F64, ...]) -> F64:
        """The samples :meth:`draws` stand for, inside a body of this size (local frame)."""

    def place_many(self, sizes: F64, n: int, draws: tuple[F64, ...]) -> F64:
        """:meth:`place` of each run of n stacked draws in a body of its size (k, p)."""
        return np.concatenate([
            self.place(size, tuple(d[k * n:(k + 1) * n] for d in draws))
            for k, size in enumerate(sizes)
        ])

    def levels(self, sizes: F64, counts: I64, q: F64) -> F64:
        """:meth:`level` of each run of stacked local points, counts[k] of them in a body of
        size sizes[k] (the same numbers)."""
        parts = np.split(q, np.cumsum(counts)[:-1])
        return np.concatenate([self.level(size, part) for size, part in zip(sizes, parts,
                                                                            strict=True)])

    @abstractmethod
    def radius(self, size: F64) -> float:
        """Radius of the smallest centred sphere holding the body."""

    def reach(self, size: F64) -> float:
        """A centred radius holding the body, as bodies being fitted are bounded
        (for an ellipsoid the length of its radii vector, looser than :meth:`radius`)."""
        return vector_norm(size)

    def length(self, size: F64) -> float:
        """Characteristic length (m) of the body: its longest extent."""
        return 2.0 * float(size.max())

    def contact_radius(self, size: F64) -> float:
        """Radius of the body's contact patch: its smallest half size."""
        return float(size.min())

    # -------------------------------------------------------------- fitting

    def initial_size(self, local: F64, half: F64, tiny: float, share: float) -> F64:
        """Size before scaling, from centred local points and their robust half extents
        (``share`` of the points inside)."""
        return half.copy()

    def floor_size(self, tiny: float) -> F64 | float:
        """Smallest size a fitted body keeps (elementwise lower bound)."""
        return tiny

    def major_axis(self, w: F64) -> int:
        """The local axis an axial cut shortens, given the squared direction cosines w."""
        return int(np.argmax(w))

    def cut(self, size: F64, floor: F64, d: F64, w: F64, step: float) -> tuple[F64, F64]:
        """(new size, local centre shift) of a cut facing local unit direction d with axis
        weights w, each half size losing ``step`` of itself times its weight, the far side
        kept fixed; never below ``floor``."""
        delta = np.minimum(step * size * w, 2.0 * (size - floor)) / 2.0
        return size - delta, -np.sign(d) * delta

    def grow_extent(self, size: F64) -> F64:
        """(3,) local half extents along each axis."""
        return np.asarray(size, np.float64)

    def grow(self, size: F64, delta: F64) -> F64:
        """Size grown by local per-axis extents delta (3,)."""
        return size + delta

    def finish(self, size: F64) -> tuple[Shape, F64]:
        """The shape and size a fitted body ends as."""
        return self, size.copy()


class Ellipsoid(Shape):
    """Solid ellipsoid; size (3,) radii along local X, Y, Z."""

    kind = "ellipsoid"

    def level(self, size: F64, q: F64) -> F64:
        return row_norms(np.asarray(q, np.float64) / np.broadcast_to(size, (3,)))

    def volume(self, size: F64) -> float:
        return 4.0 / 3.0 * math.pi * float(np.prod(size))

    def principal_inertia(self, size: F64, mass: float) -> F64:
        a2: F64 = np.asarray(size, np.float64) ** 2
        out: F64 = (a2.sum() - a2) * (mass / 5.0)  # (b² + c², a² + c², a² + b²)
        return out

    def support(self, size: F64, d: F64) -> float:
        return float(np.sqrt(((d * size) ** 2).sum()))

    def surface_points(self, size: F64) -> F64:
        return _SPHERE * size

    def place(self, size: F64, draws: tuple[F64, ...]) -> F64:
        return draws[0] * size

    def radius(self, size: F64) -> float:
        return float(np.asarray(size, np.float64).max())


class Sphere(Shape):
    """Solid sphere; size (1,) radius."""

    kind = "sphere"

    def level(self, size: F64, q: F64) -> F64:
        return row_norms(np.asarray(q, np.float64) / np.full(3, size[0]))

    def volume(self, size: F64) -> float:
        return 4.0 / 3.0 * math.pi * float(size[0]) ** 3

    def principal_inertia(self, size: F64, mass: float) -> F64:
        return np.full(3, 0.4 * mass * float(size[0]) ** 2)

    def support(self, size: F64, d: F64) -> float:
        return float(size[0])

    def surface_points(self, size: F64) -> F64:
        return np.asarray(_SPHERE * size[0], np.float64)

    def place(self, size: F64, draws: tuple[F64, ...]) -> F64:
        return np.asarray(draws[0] * size[0], np.float64)

    def radius(self, size: F64) -> float:
        return float(np.asarray(size, np.float64).max())

    def contact_radius(self, size: F64) -> float:
        return float(size[0])


class Box(Shape):
    """Solid box; size (3,) half extents along local X, Y, Z."""

    kind = "box"

    def level(self, size: F64, q: F64) -> F64:
        a = np.abs(np.asarray(q, np.float64) / size)
        return np.asarray(np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2]), np.float64)

    def volume(self, size: F64) -> float:
        return 8.0 * float(np.prod(size))

    def principal_inertia(self, size: F64, mass: float) -> F64:
        a2: F64 = np.asarray(size, np.float64) ** 2
        out: F64 = (a2.sum() - a2) * (mass / 3.0)  # (b² + c², a² + c², a² + b²)
        return out

    def support(self, size: F64, d: F64) -> float:
        return float((np.abs(d) * size).sum())

    def surface_points(self, size: F64) -> F64:
        cube = _SPHERE / np.abs(_SPHERE).max(axis=1, keepdims=True)
        return np.vstack([cube, _CORNERS]) * size

    def draws(self, n: int, rng: np.random.Generator) -> tuple[F64, ...]:
        return _unit_ball(n, rng), rng.random((n, 3))  # the ball: the same stream for every kind

    def lattice_draws(self, n: int) -> tuple[F64, ...]:
        u = _lattice(n)
        return u[:, :3], u[:, 3:6]

    def place(self, size: F64, draws: tuple[F64, ...]) -> F64:
        return (draws[1] * 2.0 - 1.0) * size

    def radius(self, size: F64) -> float:
        return vector_norm(size)


class Capsule(Shape):
    """Solid capsule along local Y; size (radius, half_height of its cylinder)."""

    kind = "capsule"

    def level(self, size: F64, q: F64) -> F64:
        """Solves dist(q, s * segment) = s * r for s."""
        q = np.asarray(q, np.float64)
        r, h = float(size[0]), float(size[1])
        x, z = q[:, 0], q[:, 2]
        rho = np.hypot(x, z)
        a = np.abs(q[:, 1])
        side = rho / r
        if h <= EPS:
            return np.asarray(np.sqrt(rho**2 + a**2) / r, np.float64)
        capped = (side * h < a).nonzero()[0]  # the rest lie beside the cylinder
        if len(capped) == 0:
            return side
        ac, rc = a[capped], rho[capped]
        c = ac**2 + rc**2
        b = 2.0 * ac * h
        disc = np.maximum(b**2 + 4.0 * (r**2 - h**2) * c, 0.0)
        side[capped] = 2.0 * c / np.maximum(b + np.sqrt(disc), EPS)
        return side

    def volume(self, size: F64) -> float:
        r, h = float(size[0]), float(size[1])
        return math.pi * r * r * 2.0 * h + 4.0 / 3.0 * math.pi * r**3

    def principal_inertia(self, size: F64, mass: float) -> F64:
        r, h = float(size[0]), float(size[1])
        v_cyl, v_sph = 2.0 * math.pi * r * r * h, 4.0 / 3.0 * math.pi * r**3
        m_cyl = mass * v_cyl / (v_cyl + v_sph)
        m_sph = mass - m_cyl
        axial = 0.5 * m_cyl * r * r + 0.4 * m_sph * r * r
        across = m_cyl * (r * r / 4.0 + h * h / 3.0) + m_sph * (0.4 * r * r + h * h + 0.75 * h * r)
        return np.array([across, axial, across])

    def support(self, size: F64, d: F64) -> float:
        return float(size[0] + size[1] * abs(d[1]))

    def surface_points(self, size: F64) -> F64:
        s = _SPHERE
        r, h = float(size[0]), float(size[1])
        caps = s * r + _SPHERE_CAP * np.array([0.0, h, 0.0])
        ring = s * np.array([r, 0.0, r]) / _SPHERE_RING
        ring[:, 1] = s[:, 1] * h
        return np.vstack([caps, ring])

    def draws(self, n: int, rng: np.random.Generator) -> tuple[F64, ...]:
        """The unit ball, then which points lie in the cylinder, their radii and heights."""
        return _unit_ball(n, rng), rng.random(n), rng.random(n), rng.random(n)

    def lattice_draws(self, n: int) -> tuple[F64, ...]:
        u = _lattice(n)
        return u[:, :3], u[:, 3], u[:, 4], u[:, 5]

    def place_many(self, sizes: F64, n: int, draws: tuple[F64, ...]) -> F64:
        r = np.repeat(np.asarray(sizes, np.float64)[:, 0], n)
        h = np.repeat(np.asarray(sizes, np.float64)[:, 1], n)
        return self._place(r, h, (2.0 * h) / (2.0 * h + 4.0 / 3.0 * r), draws)

    def levels(self, sizes: F64, counts: I64, q: F64) -> F64:
        """The levels of each run at once: per-point radius, half height and the
        radicand's factor (computed per body as :meth:`level` does)."""
        sizes = np.asarray(sizes, np.float64)
        q = np.asarray(q, np.float64)
        four = np.array([4.0 * (float(r) ** 2 - float(h) ** 2) for r, h in sizes])
        r, h, four = (np.repeat(v, counts) for v in (sizes[:, 0], sizes[:, 1], four))
        x, z = q[:, 0], q[:, 2]
        rho = np.hypot(x, z)
        a = np.abs(q[:, 1])
        side = rho / r
        flat = h <= EPS
        capped = (~flat & (side * h < a)).nonzero()[0]
        if flat.any():
            sphere = flat.nonzero()[0]
            side[sphere] = np.sqrt(rho[sphere] ** 2 + a[sphere] ** 2) / r[sphere]
        if len(capped):
            ac, rc, hc = a[capped], rho[capped], h[capped]
            c = ac**2 + rc**2
            b = 2.0 * ac * hc
            disc = np.maximum(b**2 + four[capped] * c, 0.0)
            side[capped] = 2.0 * c / np.maximum(b + np.sqrt(disc), EPS)
        return side

    def place(self, size: F64, draws: tuple[F64, ...]) -> F64:
        r, h = float(size[0]), float(size[1])
        return self._place(r, h, (2.0 * h) / (2.0 * h + 4.0 / 3.0 * r), draws)

    @staticmethod
    def _place(r: F64 | float, h: F64 | float, share: F64 | float,
               draws: tuple[F64, ...]) -> F64:
        """Samples of radius r and half height h (floats, or one of each per sample), the
        points whose draw is below ``share`` in the cylinder."""
        ball, part, radii, heights = draws
        in_cyl = (part < share).nonzero()[0]
        r_cyl = r[in_cyl] if isinstance(r, np.ndarray) else r
        h_cyl = h[in_cyl] if isinstance(h, np.ndarray) else h
        radial = np.sqrt(radii[in_cyl]) * r_cyl
        y = (heights[in_cyl] * 2.0 - 1.0) * h_cyl
        pts = ball * (r[:, None] if isinstance(r, np.ndarray) else r)
        pts[:, 1] += np.where(ball[:, 1] >= 0, h, -h)  # the caps' centres
        x, z = ball[in_cyl, 0], ball[in_cyl, 2]
        norm = np.maximum(np.sqrt(x * x + z * z), EPS)
        pts[in_cyl, 0] = x / norm * radial
        pts[in_cyl, 1] = y
        pts[in_cyl, 2] = z / norm * radial
        return pts

    def radius(self, size: F64) -> float:
        return float(size[0] + size[1])

    def reach(self, size: F64) -> float:
        return float(size[0] + size[1])

    def length(self, size: F64) -> float:
        return 2.0 * (float(size.max()) + float(size[0]))

    def contact_radius(self, size: F64) -> float:
        return float(size[0])

    def initial_size(self, local: F64, half: F64, tiny: float, share: float) -> F64:
        r = max(quantile(np.hypot(local[:, 0], local[:, 2]), share), tiny)
        return np.array([r, max(float(half[1]) - r, 0.0)])

    def floor_size(self, tiny: float) -> F64 | float:
        return np.array([tiny, 0.0])

    def major_axis(self, w: F64) -> int:
        return 1

    def cut(self, size: F64, floor: F64, d: F64, w: F64, step: float) -> tuple[F64, F64]:
        r, h = float(size[0]), float(size[1])
        dy = step * (h + r) * w[1] / 2.0
        dh = min(dy, h - float(floor[1]))
        dr = step * r * (w[0] + w[2]) / 2.0 + (dy - dh)
        dr = min(dr, r - float(floor[0]))
        radial = np.array([d[0], 0.0, d[2]])
        radial = radial / max(vector_norm(radial), EPS)
        shift = -np.sign(d[1]) * dh * np.array([0.0, 1.0, 0.0]) - dr * radial
        return np.array([r - dr, h - dh]), shift

    def grow_extent(self, size: F64) -> F64:
        r, h = float(size[0]), float(size[1])
        return np.array([r, h + r, r])

    def grow(self, size: F64, delta: F64) -> F64:
        r, h = float(size[0]), float(size[1])
        dr = max(float(delta[0]), float(delta[2]))
        return np.array([r + dr, h + max(float(delta[1]) - dr, 0.0)])

    def finish(self, size: F64) -> tuple[Shape, F64]:
        """A capsule with no cylinder left is a sphere."""
        if size[1] <= SPHERE_SHARE * size[0]:
            return SPHERES, size[:1].copy()
        return self, size.copy()


def inside(shape: Shape, size: F64, centre: F64, axes: F64, world: F64) -> NDArray[np.bool_]:
    """Whether each world point (n, 3) is inside the body (level <= 1) of this shape, size,
    centre and axes (columns: local X, Y, Z); levels are computed only for the points
    within its reach, the others lying outside."""
    d = world - centre
    near = within_ball(d, shape.reach(size))
    out = np.zeros(len(d), bool)
    if len(near):
        out[near] = shape.level(size, d[near] @ axes) <= 1.0
    return out


def within_level(shape: Shape, size: F64, centre: F64, axes: F64, world: F64,
                 grown: float) -> NDArray[np.bool_]:
    """Whether each world point (n, 3) has level <= ``grown``, the verdicts of levels of all
    n points at once: levels are computed only for the points within the grown reach, never
    for one row of several alone (a one-row product is a vector product, its own rounding)."""
    d = world - centre
    near = within_ball(d, shape.reach(size) * grown)
    out = np.zeros(len(d), bool)
    if len(near) == 1 and len(d) > 1:
        near = np.array([near[0], 1 - min(int(near[0]), 1)])  # with a second point
    if len(near):
        out[near] = shape.level(size, d[near] @ axes) <= grown
    return out


def clear_of(shape: Shape, size: F64, centre: F64, axes: F64, world: F64, grown: float) -> bool:
    """True when every world point (n, 3) lies outside the body grown to level ``grown``
    (level > grown, as ``level(...).min() > grown`` says); levels are computed only for the
    points within the grown reach."""
    d = world - centre
    near = within_ball(d, shape.reach(size) * grown)
    return bool(np.all(shape.level(size, d[near] @ axes) > grown)) if len(near) else True


def within_ball(d: F64, reach: float) -> I64:
    """Indices of the offsets d (n, 3) not farther than ``reach`` (grown by REACH_SLACK);
    a NaN offset counts as within."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    r = reach * (1.0 + REACH_SLACK)
    return np.asarray((~(x * x + y * y + z * z > r * r)).nonzero()[0], np.int64)


SPHERES = Sphere()
SHAPES: dict[ShapeKind, Shape] = {s.kind: s for s in (Ellipsoid(), Capsule(), Box(), SPHERES)}
assert tuple(SHAPES) == SHAPE_KINDS


def shape_of(kind: str) -> Shape:
    """The shape class instance of a kind; ValueError naming the kinds for any other."""
    try:
        return SHAPES[kind]  # type: ignore[index]
    except KeyError:
        raise ValueError(f"unknown body shape {kind!r}; choose one of {', '.join(SHAPES)}") from None
