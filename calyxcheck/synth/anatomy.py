"""A synthetic kidney collecting system built from smooth implicit primitives.

Coordinates are the CT's world frame in millimetres: +z superior, +x lateral, +y anterior.
The lumen is the set where :meth:`Anatomy.sdf` < 0. It is a smooth union of branches (ureter,
renal pelvis, major calyces, minor calyces) each a swept sphere of varying radius along a
centreline; every minor calyx ends in a cup: a sphere with a papilla pushed into its far end.

Labels follow the paper's CT segmentation: 0 background, 1 the pelvis + ureter (+ the major
calyces' infundibula, which the paper does not score either), and 2, 3, … one per minor calyx.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

PELVIS_LABEL = 1
SAMPLE_SPACING_MM = 0.25   # centreline sampling; the scallop error of the swept spheres is ~s²/8r
SMOOTH_K_MM = 1.5          # fillet width of the smooth union at junctions
FAR_MM = 1.0e3             # "very far" stand-in for +inf inside the smooth-min arithmetic


@dataclass
class Lobe:
    """One more papilla's cup of a compound calyx (all mm): a sphere minus its papilla."""

    center: np.ndarray          # (3,)
    radius: float
    papilla_center: np.ndarray  # (3,)
    papilla_radius: float

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) signed distance of the lobe, mm."""
        d_sphere = np.linalg.norm(p - self.center, axis=1) - self.radius
        d_pap = np.linalg.norm(p - self.papilla_center, axis=1) - self.papilla_radius
        return np.maximum(d_sphere, -d_pap)


@dataclass
class Cup:
    """The cup-shaped end of a minor calyx (all mm).

    A simple calyx drains one papilla: one sphere with the papilla pushed into its far end. A
    compound calyx (fused papillae, most often at the poles) drains two or three: ``lobes`` are
    the further papillae's cups, blended into the first; the whole is one calyx, one label.
    """

    center: np.ndarray          # (3,)
    axis: np.ndarray            # (3,) unit, pointing out of the infundibulum into the cup
    radius: float
    papilla_center: np.ndarray  # (3,)
    papilla_radius: float
    lobes: list[Lobe] = field(default_factory=list)

    @property
    def compound(self) -> bool:
        return bool(self.lobes)

    def spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres (k, 3) and radii (k,) of the cup's spheres, mm: the first cup, then the lobes."""
        c = np.array([self.center] + [lb.center for lb in self.lobes], float)
        return c, np.array([self.radius] + [lb.radius for lb in self.lobes], float)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) signed distance of the cup (sphere minus papilla, and the lobes), mm."""
        d_sphere = np.linalg.norm(p - self.center, axis=1) - self.radius
        d_pap = np.linalg.norm(p - self.papilla_center, axis=1) - self.papilla_radius
        d = np.maximum(d_sphere, -d_pap)
        for lobe in self.lobes:
            d = smooth_min(d, lobe.sdf(p), 1.0)
        return d


@dataclass
class Branch:
    """One tube of the collecting system.

    ``centerline`` (n, 3) mm runs from the proximal end (towards the ureter) to the distal end;
    ``radius`` (n,) mm is the lumen radius along it.
    """

    name: str
    kind: str                 # "ureter" | "pelvis" | "major" | "minor"
    label: int
    centerline: np.ndarray
    radius: np.ndarray
    parent: int | None = None
    cup: Cup | None = None
    hard_to_reach: bool = False
    _tree: cKDTree | None = field(default=None, repr=False)

    def __post_init__(self):
        self.centerline, self.radius = _resample(self.centerline, self.radius, SAMPLE_SPACING_MM)
        self._tree = cKDTree(self.centerline)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.diff(self.centerline, axis=0), axis=1).sum())

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.radius.max()
        lo, hi = self.centerline.min(0) - r, self.centerline.max(0) + r
        if self.cup is not None:
            c, rad = self.cup.spheres()
            lo = np.minimum(lo, (c - rad[:, None]).min(axis=0))
            hi = np.maximum(hi, (c + rad[:, None]).max(axis=0))
        return lo, hi

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) signed distance of this branch alone, mm (negative inside)."""
        k = min(8, len(self.centerline))
        dist, idx = self._tree.query(p, k=k)
        d = (dist - self.radius[idx]).min(axis=1)
        if self.cup is not None:
            d = smooth_min(d, self.cup.sdf(p), 1.0)
        return d


def smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (a fillet of width ~k where a and b are both small)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _resample(pts: np.ndarray, radius: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(np.ceil(s[-1] / spacing)) + 1)
    s_new = np.linspace(0.0, s[-1], n)
    out = np.stack([np.interp(s_new, s, pts[:, i]) for i in range(3)], axis=1)
    return out, np.interp(s_new, s, radius)


def bezier(ctrl: np.ndarray, n: int = 64) -> np.ndarray:
    """(m, 3) control points -> (n, 3) points of the Bézier curve (de Casteljau)."""
    t = np.linspace(0.0, 1.0, n)[:, None, None]
    pts = np.broadcast_to(ctrl[None], (n,) + ctrl.shape).copy()
    while pts.shape[1] > 1:
        pts = (1 - t) * pts[:, :-1] + t * pts[:, 1:]
    return pts[:, 0]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _rotate_towards(d: np.ndarray, angle_deg: float, azimuth_rad: float) -> np.ndarray:
    """Tilt unit vector ``d`` by ``angle_deg`` towards the direction at ``azimuth_rad`` around it."""
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(d, a))
    v = np.cross(d, u)
    perp = np.cos(azimuth_rad) * u + np.sin(azimuth_rad) * v
    th = np.radians(angle_deg)
    return _unit(np.cos(th) * d + np.sin(th) * perp)


@dataclass
class Anatomy:
    """A whole collecting system: branches plus the smooth-union SDF and labels."""

    branches: list[Branch]
    seed: int
    pelvis_type: str = ""       # Sampaio's A1 | A2 | B1 | B2 (the varied family); "" classic

    @property
    def calyces(self) -> list[Branch]:
        return [b for b in self.branches if b.kind == "minor"]

    def calyx_table(self) -> list[dict]:
        """Rows ``{label, name}`` for every minor calyx, in label order."""
        return [{"label": b.label, "name": b.name} for b in self.calyces]

    def bbox(self, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        lo = np.min([b.bbox()[0] for b in self.branches], axis=0) - margin
        hi = np.max([b.bbox()[1] for b in self.branches], axis=0) + margin
        return lo, hi

    def _branch_distances(self, p: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n_branches, n) per-branch SDFs; FAR_MM outside each branch's box."""
        out = np.full((len(self.branches), len(p)), FAR_MM)
        margin = 2 * SMOOTH_K_MM + 1.0
        for i, b in enumerate(self.branches):
            lo, hi = b.bbox()
            near = np.all((p >= lo - margin) & (p <= hi + margin), axis=1)
            if near.any():
                out[i, near] = b.sdf(p[near])
        return out

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """(n, 3) mm -> (n,) signed distance to the lumen wall, mm (negative inside)."""
        p = np.atleast_2d(np.asarray(p, float))
        d = self._branch_distances(p)
        acc = d[0]
        for row in d[1:]:
            acc = smooth_min(acc, row, SMOOTH_K_MM)
        return acc

    def sdf_and_labels(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) -> signed distance (n,) mm and label (n,) int (0 where outside the lumen)."""
        p = np.atleast_2d(np.asarray(p, float))
        d = self._branch_distances(p)
        acc = d[0]
        for row in d[1:]:
            acc = smooth_min(acc, row, SMOOTH_K_MM)
        owner = np.argmin(d, axis=0)
        labels = np.array([b.label for b in self.branches])[owner]
        labels[acc >= 0] = 0
        return acc, labels

    def label_volume(self, voxel_mm: float = 0.5, margin_mm: float = 3.0):
        """Sample the anatomy on a grid.

        Returns
        -------
        labels : (nx, ny, nz) uint8 label volume, indexed in the grid's own axis order
        sdf : (nx, ny, nz) float32 signed distance, mm
        origin : (3,) world position of voxel (0, 0, 0), mm
        """
        lo, hi = self.bbox(margin_mm)
        lo = np.floor(lo / voxel_mm) * voxel_mm
        shape = np.ceil((hi - lo) / voxel_mm).astype(int) + 1
        axes = [lo[i] + voxel_mm * np.arange(shape[i]) for i in range(3)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        pts = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
        sdf = np.empty(len(pts), np.float32)
        labels = np.empty(len(pts), np.uint8)
        for s in range(0, len(pts), 1_000_000):
            d, lab = self.sdf_and_labels(pts[s:s + 1_000_000])
            sdf[s:s + 1_000_000], labels[s:s + 1_000_000] = d, lab
        return labels.reshape(shape), sdf.reshape(shape), lo


# ---------------------------------------------------------------------- generation
@dataclass(frozen=True)
class AnatomyParams:
    """What a generated collecting system draws from.

    ``family`` picks the generator: ``classic`` (the first one: 2-3 major calyces, each ending
    in a crown of simple minor calyces on tube-like infundibula; the ``tiny`` and ``demo``
    presets) or ``varied`` (:mod:`calyxcheck.synth.kidneys`: Sampaio's pelvis types, 7-13 minor
    calyces, compound calyces, short or long, narrow or wide infundibula; the ``paper`` and
    ``varied`` presets). The defaults below are the classic family's; the varied family's are
    :data:`calyxcheck.synth.kidneys.VARIED`, which reads ``calyx_depth`` as the infundibulum's
    length.
    """

    n_minor: tuple[int, int] = (5, 9)        # inclusive range of minor calyces
    n_major: tuple[int, int] = (2, 3)
    cup_radius: tuple[float, float] = (4.5, 5.5)        # 9–11 mm wide cups
    infundibulum_radius: tuple[float, float] = (2.3, 2.9)
    calyx_depth: tuple[float, float] = (15.0, 28.0)     # junction -> far wall of the cup
    p_hard_to_reach: float = 0.8             # chance that one lower-pole calyx turns back sharply
    min_wall_mm: float = 1.5                 # tissue kept between neighbouring calyces
    family: str = "classic"


FAMILIES = ("classic", "varied")


def generate_anatomy(seed: int, params: AnatomyParams = AnatomyParams(), max_tries: int = 200) -> Anatomy:
    """A random, anatomically plausible collecting system; deterministic per seed.

    Raises RuntimeError if no non-overlapping layout is found in ``max_tries`` attempts (never
    observed for the default parameters).
    """
    if params.family not in FAMILIES:
        raise ValueError(f"unknown anatomy family {params.family!r}; choose one of {FAMILIES}")
    if params.family == "varied":
        from .kidneys import generate_varied

        return generate_varied(seed, params, max_tries)
    rng = np.random.default_rng(seed)
    for _ in range(max_tries):
        anatomy = _try_generate(rng, params, seed)
        if anatomy is not None:
            return anatomy
    raise RuntimeError(f"no valid anatomy for seed {seed} after {max_tries} tries")


def pelvis_and_ureter(rng: np.random.Generator, r_pelvis: float, reach_mm: float = 4.0) -> list[Branch]:
    """[pelvis, ureter]: the renal pelvis, a slightly tilted funnel at the origin whose upper
    end lies ``reach_mm`` from it (radius ``r_pelvis`` mm there, 0.8 of it at the lower end),
    and the ureter, which leaves it inferomedially and runs down ~45 mm."""
    tilt = _rotate_towards(np.array([0.0, 0.0, 1.0]), rng.uniform(-15, 15), rng.uniform(0, 2 * np.pi))
    pel = np.stack([-tilt * 4.0, tilt * reach_mm])
    pelvis = Branch("pelvis", "pelvis", PELVIS_LABEL, pel, np.array([r_pelvis * 0.8, r_pelvis]))
    start = np.array([-2.0, 0.0, -r_pelvis * 0.6])
    end = start + np.array([rng.uniform(-14, -6), rng.uniform(-4, 4), -rng.uniform(38, 48)])
    mid = 0.5 * (start + end) + rng.normal(0, 3.0, 3) * np.array([1, 1, 0])
    ureter = bezier(np.stack([end, mid, start, np.zeros(3)]))
    return [pelvis, Branch("ureter", "ureter", PELVIS_LABEL, ureter,
                           np.linspace(2.4, 3.5, len(ureter)), parent=0)]


def _try_generate(rng: np.random.Generator, prm: AnatomyParams, seed: int) -> Anatomy | None:
    r_pelvis = rng.uniform(6.5, 8.0)
    branches = pelvis_and_ureter(rng, r_pelvis)

    n_major = int(rng.integers(prm.n_major[0], prm.n_major[1] + 1))
    n_minor = int(rng.integers(prm.n_minor[0], prm.n_minor[1] + 1))
    n_minor = max(n_minor, n_major)
    elev = {2: [50.0, -50.0], 3: [55.0, 0.0, -55.0]}[n_major]
    pole_names = {2: ["upper", "lower"], 3: ["upper", "middle", "lower"]}[n_major]
    per_major = np.full(n_major, n_minor // n_major)
    per_major[rng.permutation(n_major)[: n_minor % n_major]] += 1

    label = PELVIS_LABEL + 1
    for m in range(n_major):
        e = np.radians(elev[m] + rng.uniform(-10, 10))
        az = np.radians(rng.uniform(-20, 20))
        d = _unit(np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)]))
        p0 = d * r_pelvis * 0.5
        length = rng.uniform(10, 15)
        p2 = p0 + d * length
        bend = rng.normal(0, 2.0, 3)
        major = bezier(np.stack([p0, 0.5 * (p0 + p2) + bend, p2]))
        r_major = rng.uniform(3.0, 3.6)
        branches.append(Branch(f"{pole_names[m]} major", "major", PELVIS_LABEL, major,
                               np.full(len(major), r_major), parent=0))
        major_idx = len(branches) - 1
        major_dir = _unit(major[-1] - major[-2])
        hard_slot = (pole_names[m] == "lower" and rng.random() < prm.p_hard_to_reach)
        azimuths = rng.uniform(0, 2 * np.pi) + np.arange(per_major[m]) * 2 * np.pi / per_major[m]
        for k in range(per_major[m]):
            hard = hard_slot and k == 0
            for _attempt in range(40):
                br = _make_minor(rng, prm, major[-1], major_dir, azimuths[k] + rng.normal(0, 0.3),
                                 hard, label, major_idx, f"{pole_names[m]}-{k + 1}")
                if _fits(br, branches, prm):
                    branches.append(br)
                    break
            else:
                return None
            label += 1

    anatomy = Anatomy(branches, seed)
    lo, hi = anatomy.bbox()
    if np.any(hi - lo > 150.0):
        return None
    return anatomy


def _make_minor(rng, prm: AnatomyParams, root: np.ndarray, major_dir: np.ndarray, azimuth: float,
                hard: bool, label: int, parent: int, name: str) -> Branch:
    angle = rng.uniform(105, 125) if hard else rng.uniform(25, 65)
    d = _rotate_towards(major_dir, angle, azimuth)
    r_cup = rng.uniform(*prm.cup_radius)
    r_inf = rng.uniform(*prm.infundibulum_radius)
    depth = rng.uniform(*prm.calyx_depth)
    # the infundibulum ends where the cup's sphere begins: depth = infundibulum + 2·r_cup·0.8
    inf_len = max(depth - 1.6 * r_cup, 4.0)
    if hard:
        # a lower-pole calyx that turns back: the path keeps going along the major first,
        # then bends through > 100° with a radius the scope tip can follow
        c1 = root + major_dir * 4.0
        c2 = c1 + d * 3.0
        end = root + major_dir * 2.0 + d * inf_len
        ctrl = np.stack([root, c1, c2, end])
    else:
        end = root + d * inf_len
        ctrl = np.stack([root, root + major_dir * 2.0 + d * 1.0, end])
    line = bezier(ctrl)
    axis = _unit(line[-1] - line[-3])
    center = line[-1] + axis * 0.8 * r_cup
    pap_r = rng.uniform(0.45, 0.6) * r_cup
    pap_c = center + axis * (r_cup + 0.45 * pap_r)
    cup = Cup(center, axis, r_cup, pap_c, pap_r)
    radius = np.linspace(r_inf * 1.1, r_inf, len(line))
    return Branch(name, "minor", label, line, radius, parent=parent, cup=cup, hard_to_reach=hard)


def _fits(br: Branch, branches: list[Branch], prm: AnatomyParams) -> bool:
    """True when the new calyx keeps ``min_wall_mm`` of tissue to every branch except its root."""
    return all(c >= prm.min_wall_mm for c in clearances(br, branches))


def clearances(br: Branch, branches: list[Branch]) -> list[float]:
    """Tissue (mm) between a new calyx ``br`` and each of ``branches``, in their order.

    The first few mm of a calyx merge with its parent by design, and siblings share their
    junction, so those parts are left out: 5 mm, or ``2 r - 1.5`` mm for an infundibulum of
    radius r over 3.25 mm at its root (two tubes of radius r that leave one point 60 degrees apart have a
    1.5 mm wall between them after about 2 r + 1.5 mm, so wide infundibula merge over a
    longer junction); the parent and the pelvis only have to stay clear of the cup."""
    s = _arclength(br.centerline)
    junction = _junction_mm(br)
    own = br.centerline[s > junction]
    own_r = br.radius[s > junction]
    centres, radii = br.cup.spheres()
    cup_pts = np.concatenate([c + r * _sphere_points(64) for c, r in zip(centres, radii)])
    out = []
    for other in branches:
        other_pts = other.centerline
        other_r = other.radius
        if other.parent == br.parent and other.kind == "minor":
            keep = _arclength(other.centerline) > max(junction, _junction_mm(other))
            other_pts, other_r = other_pts[keep], other_r[keep]
        if other.cup is not None:
            oc, orad = other.cup.spheres()
            other_pts = np.concatenate([other_pts, oc])
            other_r = np.concatenate([other_r, orad])
        tree = cKDTree(other_pts)
        if other is branches[br.parent] or other.kind == "pelvis":
            dist, idx = tree.query(cup_pts)
            out.append(float(np.min(dist - other_r[idx])))
            continue
        gaps = []
        for pts, r in ((own, own_r), (centres, radii)):
            if len(pts):
                dist, idx = tree.query(pts)
                gaps.append(float(np.min(dist - r - other_r[idx])))
        out.append(min(gaps))
    return out


def _junction_mm(br: Branch) -> float:
    """Length (mm) of a calyx's start that merges with its parent and siblings."""
    return max(5.0, 2.0 * float(br.radius[0]) - 1.5)


def _arclength(line: np.ndarray) -> np.ndarray:
    """(n, 3) polyline -> (n,) cumulative length from its first point, mm."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])


def _sphere_points(n: int) -> np.ndarray:
    """(n, 3) roughly uniform unit vectors (Fibonacci sphere)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
