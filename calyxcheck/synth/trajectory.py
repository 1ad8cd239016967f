"""Scope-like camera trajectories through a synthetic collecting system.

The camera is the tip of a flexible ureteroscope: it sits ``TIP_MM`` ahead of a *pivot* that
travels on the lumen's centreline, and looks along the scope (the branch's distal direction),
also while the scope is being withdrawn. Inside a cup the tip deflects and sweeps a cone, which
gives the parallax SfM needs (a camera turning in place has none). Motion per frame is capped
(translation and rotation) except inside deliberately erratic stretches.

Three styles:

* ``reference`` — slow, thorough expert exploration: every calyx entered, full sweeps.
* ``expert`` — the same intent at normal speed (the EM-tracked validation query).
* ``trainee`` — normal speed; skips 0–2 calyces, only glances into some others, sweeps less, and
  has erratic, blurred stretches.

Every calyx gets an *intent* (``visit`` | ``glance`` | ``skip``); the expert annotation derived
from it marks glances and skips as missed, as the paper's annotators did. With a scope's
clearance (``clearance_mm``), a visit to a calyx that the scope cannot reach (its infundibulum,
or a branch on the way, is too narrow) becomes ``look-in``: the tip stops at the narrow mouth
and looks in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..camera import look_at
from .anatomy import Anatomy, Branch
from .phantom import Phantom

TIP_MM = 2.0
FPS = 30.0
CAMERA_MARGIN_MM = 0.6   # the classic family's clearance of the camera centre to the wall
SCOPE_RADIUS_MM = 1.5    # the varied family's: a 9 Fr flexible ureteroscope's tip


@dataclass(frozen=True)
class Style:
    speed_mm: float       # pivot speed in transit, mm per frame
    cup_speed_mm: float   # camera speed during sweeps, mm per frame
    turn_deg: float       # rotation cap, degrees per frame
    sweep_loops: float    # azimuthal loops of the deflection sweep in a cup
    sweep_deg: float      # cone half-angle of the sweep
    hold_s: float = 0.0   # pause looking at the papilla


STYLES = {
    "reference": Style(speed_mm=0.30, cup_speed_mm=0.20, turn_deg=2.0, sweep_loops=1.0, sweep_deg=42.0, hold_s=0.3),
    "expert": Style(speed_mm=0.60, cup_speed_mm=0.40, turn_deg=4.0, sweep_loops=0.75, sweep_deg=38.0, hold_s=0.2),
    "trainee": Style(speed_mm=0.65, cup_speed_mm=0.45, turn_deg=4.5, sweep_loops=0.5, sweep_deg=34.0),
}


@dataclass
class Trajectory:
    """Ground-truth camera poses of one video, cam_from_world (CT) in mm, one per frame."""

    R: np.ndarray              # (n, 3, 3)
    t: np.ndarray              # (n, 3)
    position_mm: np.ndarray    # (n, 3) camera centres
    erratic: np.ndarray        # (n,) bool: inside a deliberately erratic stretch
    intent: dict[int, str]     # calyx label -> "visit" | "glance" | "skip"
    fps: float = FPS
    style: str = ""
    in_calyx: np.ndarray = field(default=None)  # (n,) int: calyx label the camera is in, or 0

    @property
    def n_frames(self) -> int:
        return len(self.t)


# ---------------------------------------------------------------------- waypoint building
class _Path:
    """Dense waypoints: pivot position, look direction, speed (mm/frame) and a rotation cap."""

    def __init__(self):
        self.pivot: list[np.ndarray] = []
        self.look: list[np.ndarray] = []
        self.speed: list[float] = []
        self.turn: list[float] = []
        self.erratic: list[bool] = []

    def add(self, pivot, look, speed, turn, erratic=False):
        look = np.asarray(look, float)
        self.pivot.append(np.asarray(pivot, float))
        self.look.append(look / np.linalg.norm(look))
        self.speed.append(speed)
        self.turn.append(turn)
        self.erratic.append(erratic)

    def move_to(self, pivot, look, speed, turn, spacing=0.25):
        """Straight pivot motion from the last waypoint, look slerped towards ``look``."""
        if not self.pivot:
            self.add(pivot, look, speed, turn)
            return
        p0, l0 = self.pivot[-1], self.look[-1]
        l1 = np.asarray(look, float) / np.linalg.norm(look)
        ang = np.degrees(np.arccos(np.clip(l0 @ l1, -1, 1)))
        n = int(max(np.ceil(np.linalg.norm(pivot - p0) / spacing), np.ceil(ang / 1.0), 1))
        for a in np.linspace(0, 1, n + 1)[1:]:
            self.add((1 - a) * p0 + a * np.asarray(pivot), _slerp(l0, l1, a), speed, turn)

    def follow(self, line: np.ndarray, reverse: bool, speed, turn):
        """Move the pivot along a centreline, looking distally (also when withdrawing)."""
        look = _distal_tangents(line)
        idx = np.arange(len(line))[::-1] if reverse else np.arange(len(line))
        self.move_to(line[idx[0]], look[idx[0]], speed, turn)
        for i in idx[1:]:
            self.add(line[i], look[i], speed, turn)


def _slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    dot = np.clip(a @ b, -1.0, 1.0)
    if dot > 0.9995:
        v = a + t * (b - a)
    else:
        th = np.arccos(dot)
        v = (np.sin((1 - t) * th) * a + np.sin(t * th) * b) / np.sin(th)
    return v / np.linalg.norm(v)


def _distal_tangents(line: np.ndarray, ahead_mm: float = 2.5) -> np.ndarray:
    """(n, 3) -> (n, 3) unit directions from each point to the point ``ahead_mm`` further on."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    j = np.searchsorted(s, s + ahead_mm).clip(max=len(line) - 1)
    d = line[j] - line
    d[j == np.arange(len(line))] = (line[-1] - line[-2])
    # points that cannot look ahead far enough keep the last good direction
    for i in range(1, len(d)):
        if np.linalg.norm(d[i]) < 1e-6:
            d[i] = d[i - 1]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _perp_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, a)
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def _sweep(path: _Path, center: np.ndarray, axis: np.ndarray, cone_deg: float, loops: float,
           speed: float, turn: float, phase: float, advance_mm: float = 0.0):
    """Deflect the tip around ``axis``: tilt out to ``cone_deg``, loop, and come back."""
    u, v = _perp_basis(axis)
    n = max(int(loops * 120), 12)
    for k in range(n + 1):
        a = k / n
        tilt = np.radians(cone_deg) * np.sin(np.pi * min(1.0, 3 * a) / 2) * (1 - max(0.0, 3 * a - 2)) ** 0.5
        az = phase + 2 * np.pi * loops * a
        look = np.cos(tilt) * axis + np.sin(tilt) * (np.cos(az) * u + np.sin(az) * v)
        pivot = center + axis * advance_mm * np.sin(np.pi * a)
        path.move_to(pivot, look, speed, turn)


# ---------------------------------------------------------------------- trajectory generation
def generate_trajectory(phantom: Phantom, style: str, rng: np.random.Generator,
                        intents: dict[int, str] | None = None, erratic_stretches: int = 0,
                        speed_scale: float = 1.0,
                        clearance_mm: float = CAMERA_MARGIN_MM) -> Trajectory:
    """A whole exploration of ``phantom`` in ``style`` (see module docstring).

    ``intents`` maps each calyx label to visit/glance/skip (default: visit all). The exploration
    starts in the ureter, sweeps the pelvis, then works through the major calyces and their minor
    calyces in a random order, and ends back in the pelvis. ``speed_scale`` multiplies the style's
    speeds and rotation cap (the short presets explore faster to keep videos short).
    ``clearance_mm``: how far the camera centre keeps from the wall (and from stones); above
    CAMERA_MARGIN_MM it is the scope's radius, and a calyx whose infundibulum, or a branch on
    the way to it, is too narrow for it is looked into from its mouth instead of entered (its
    intent becomes ``look-in``).
    """
    anat = phantom.anatomy
    base = STYLES[style]
    st = Style(base.speed_mm * speed_scale, base.cup_speed_mm * speed_scale, base.turn_deg * speed_scale,
               base.sweep_loops, base.sweep_deg, base.hold_s)
    intents = intents or {c.label: "visit" for c in anat.calyces}
    path = _Path()
    ureter = next(b for b in anat.branches if b.kind == "ureter")
    pelvis = next(b for b in anat.branches if b.kind == "pelvis")
    start = int(0.35 * len(ureter.centerline))
    path.follow(ureter.centerline[start:], reverse=False, speed=st.speed_mm, turn=st.turn_deg)
    pel_c = pelvis.centerline.mean(axis=0)
    up = pelvis.centerline[-1] - pelvis.centerline[0]
    _sweep(path, pel_c - up / np.linalg.norm(up) * 2.0, up / np.linalg.norm(up), 50.0,
           1.0 if style == "reference" else 0.5, st.cup_speed_mm, st.turn_deg, rng.uniform(0, 2 * np.pi))

    _explore(path, anat, 0, intents, st, rng, clearance_mm)
    path.move_to(pel_c, up, st.speed_mm, st.turn_deg)

    traj = _resample(path, st, rng, erratic_stretches, style)
    traj.intent = {lab: ("look-in" if how == "visit" and not enterable(
        anat.branches[_index(anat, lab)], clearance_mm, anat) else how) for lab, how in intents.items()}
    _keep_inside(traj, phantom, clearance_mm, strict=clearance_mm > CAMERA_MARGIN_MM)
    traj.in_calyx = calyx_of_points(anat, traj.position_mm)
    return traj


def _index(anat: Anatomy, label: int) -> int:
    return next(i for i, b in enumerate(anat.branches) if b.kind == "minor" and b.label == label)


def passable(branch: Branch, clearance_mm: float) -> bool:
    """Whether a scope tip that must keep ``clearance_mm`` to the wall fits through a branch
    (its narrowest lumen radius, with 0.3 mm to spare)."""
    return float(branch.radius.min()) >= clearance_mm + 0.3


def enterable(cal: Branch, clearance_mm: float, anat: Anatomy | None = None) -> bool:
    """Whether the scope fits through a calyx's infundibulum and, given ``anat``, through every
    major branch on the way to it from the pelvis."""
    ok = passable(cal, clearance_mm)
    while anat is not None and ok and cal.parent not in (None, 0):
        cal = anat.branches[cal.parent]
        ok = passable(cal, clearance_mm)
    return ok


def _explore(path: _Path, anat: Anatomy, node: int, intents: dict[int, str], st: Style, rng,
             clearance_mm: float, minors: list[Branch] | None = None):
    """Explore the subtree of branch ``node`` from its start: the major calyces below it in a
    random order (each followed out, its own subtree explored, and followed back), then its
    minor calyces (``minors``: in the order drawn for them) in a random order, each entered,
    glanced into or looked into, or skipped. A major whose calyces are all skipped is passed
    by; its minor calyces' order is drawn all the same, so a seed's random stream does not
    depend on the intents."""
    if minors is None:
        minors = _shuffled_minors(anat, node, rng)
    kids = [i for i, b in enumerate(anat.branches) if b.parent == node and b.kind == "major"]
    for mi in (rng.permutation(kids) if kids else []):
        major = anat.branches[mi]
        order = _shuffled_minors(anat, mi, rng)
        if all(intents[c.label] == "skip" for c in _calyces_below(anat, mi)):
            continue
        if not passable(major, clearance_mm):     # too narrow for the scope: look in only
            _look_in(path, anat.branches[node], major, st, rng, clearance_mm)
            continue
        path.move_to(major.centerline[0], _distal_tangents(major.centerline)[0], st.speed_mm, st.turn_deg)
        path.follow(major.centerline, False, st.speed_mm, st.turn_deg)
        _explore(path, anat, mi, intents, st, rng, clearance_mm, order)
        path.follow(major.centerline, True, st.speed_mm, st.turn_deg)
    for cal in minors:
        how = intents[cal.label]
        if how == "skip":
            continue
        parent = anat.branches[cal.parent]
        if how == "glance":
            _glance(path, parent, cal, st, rng)
        elif not enterable(cal, clearance_mm):
            _look_in(path, parent, cal, st, rng, clearance_mm)
        else:
            _visit(path, cal, st, rng)


def _shuffled_minors(anat: Anatomy, node: int, rng) -> list[Branch]:
    """The minor calyces that branch ``node`` drains, in a random order (no draw if none)."""
    minors = [c for c in anat.calyces if c.parent == node]
    return [minors[i] for i in rng.permutation(len(minors))] if minors else []


def _calyces_below(anat: Anatomy, node: int) -> list[Branch]:
    """The minor calyces of branch ``node``'s subtree."""
    out = []
    for i, b in enumerate(anat.branches):
        if b.parent == node:
            out += [b] if b.kind == "minor" else _calyces_below(anat, i)
    return out


def _visit(path: _Path, cal: Branch, st: Style, rng):
    path.follow(cal.centerline, False, st.speed_mm, st.turn_deg)
    cup = cal.cup
    base = cal.centerline[-1]
    _sweep(path, base, cup.axis, st.sweep_deg, st.sweep_loops, st.cup_speed_mm, st.turn_deg,
           rng.uniform(0, 2 * np.pi), advance_mm=0.35 * cup.radius)
    for lobe in cup.lobes:      # a compound calyx: each further papilla's cup is swept too
        lobe_axis = (lobe.center - base) / np.linalg.norm(lobe.center - base)
        _sweep(path, base, lobe_axis, st.sweep_deg * 0.8, st.sweep_loops, st.cup_speed_mm,
               st.turn_deg, rng.uniform(0, 2 * np.pi), advance_mm=0.35 * lobe.radius)
    for _ in range(int(st.hold_s * FPS)):
        path.add(base + cup.axis * 0.2, cup.axis, st.cup_speed_mm, st.turn_deg)
    path.follow(cal.centerline, True, st.speed_mm, st.turn_deg)


def _mouth(parent: Branch, cal: Branch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A calyx's root on its parent's centreline, the direction into its mouth (3 mm in), and
    the parent's distal direction there."""
    root = cal.centerline[0]
    mouth_dir = cal.centerline[min(len(cal.centerline) - 1, 12)] - root
    mouth_dir /= np.linalg.norm(mouth_dir)
    j = int(np.argmin(np.linalg.norm(parent.centerline - root, axis=1)))
    return root, mouth_dir, _distal_tangents(parent.centerline)[j]


def _glance(path: _Path, major: Branch, cal: Branch, st: Style, rng):
    """Stop at the calyx's mouth, look in for a moment, turn away; never go in."""
    root, mouth_dir, along = _mouth(major, cal)
    back = root - along * 1.5
    path.move_to(back, mouth_dir, st.speed_mm, st.turn_deg)
    n_hold = int(rng.uniform(0.5, 1.0) * FPS)
    for k in range(n_hold):
        wob = 0.08 * np.sin(2 * np.pi * k / n_hold) * np.array(_perp_basis(mouth_dir)[0])
        path.add(back, mouth_dir + wob, st.cup_speed_mm, st.turn_deg)
    path.move_to(root - along * 0.5, along, st.speed_mm, st.turn_deg)


def _look_in(path: _Path, parent: Branch, cal: Branch, st: Style, rng, clearance_mm: float):
    """A calyx whose infundibulum is narrower than the scope: bring the tip to its mouth as
    far as the parent's lumen allows, look in along the infundibulum with a small sweep, and
    back out. The annotation calls this ``look-in``."""
    root, mouth_dir, along = _mouth(parent, cal)
    reach = max(float(parent.radius.min()) - clearance_mm, 0.0)   # tip towards the mouth
    pivot = root + mouth_dir * reach - mouth_dir * TIP_MM
    path.move_to(pivot, mouth_dir, st.speed_mm, st.turn_deg)
    _sweep(path, pivot, mouth_dir, 10.0, 1.0, st.cup_speed_mm, st.turn_deg, rng.uniform(0, 2 * np.pi))
    for _ in range(int(max(st.hold_s, 0.3) * FPS)):
        path.add(pivot, mouth_dir, st.cup_speed_mm, st.turn_deg)
    path.move_to(root - along * 0.5, along, st.speed_mm, st.turn_deg)


def _resample(path: _Path, st: Style, rng, erratic_stretches: int, style: str) -> Trajectory:
    """Walk the waypoints at the capped speeds: one frame per unit of accumulated cost."""
    pivot = np.array(path.pivot)
    look = np.array(path.look)
    cam = pivot + TIP_MM * look
    speed = np.array(path.speed)
    turn = np.array(path.turn)
    erratic = np.zeros(len(cam), bool)
    n0 = len(cam)
    for _ in range(erratic_stretches):
        # an erratic stretch: ~1–1.5 s at ~3× the speed caps, with shaking
        i0 = int(rng.uniform(0.1, 0.85) * n0)
        span = int(rng.uniform(0.04, 0.07) * n0)
        speed[i0:i0 + span] *= 3.0
        turn[i0:i0 + span] *= 3.0
        erratic[i0:i0 + span] = True
    step = np.linalg.norm(np.diff(cam, axis=0), axis=1)
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", look[1:], look[:-1]), -1, 1)))
    cost = np.maximum(step / speed[1:], ang / turn[1:])
    c = np.concatenate([[0.0], np.cumsum(cost)])
    n_frames = int(np.floor(c[-1])) + 1
    f = np.arange(n_frames, dtype=float)
    pos = np.stack([np.interp(f, c, cam[:, i]) for i in range(3)], axis=1)
    lk = np.stack([np.interp(f, c, look[:, i]) for i in range(3)], axis=1)
    err = np.interp(f, c, erratic.astype(float)) > 0.5
    # smooth out waypoint corners (a real scope has inertia), then renormalise
    pos = gaussian_filter1d(pos, 2.0, axis=0, mode="nearest")
    lk = gaussian_filter1d(lk, 2.0, axis=0, mode="nearest")
    # hand tremor, and shaking inside erratic stretches
    pos += _smooth_noise(rng, n_frames, 0.04, 6.0)
    shake = _smooth_noise(rng, n_frames, 0.12, 2.0) * err[:, None]
    lk = lk / np.linalg.norm(lk, axis=1, keepdims=True) + shake
    lk /= np.linalg.norm(lk, axis=1, keepdims=True)
    # roll: parallel-transport an up vector along the look directions, plus the operator's twist
    up = np.cross(lk[0], _perp_basis(lk[0])[0])
    twist = np.radians(25.0) * np.sin(np.linspace(0, rng.uniform(2, 4) * np.pi, n_frames) + rng.uniform(0, 6))
    R = np.empty((n_frames, 3, 3))
    t = np.empty((n_frames, 3))
    for i in range(n_frames):
        up = up - (up @ lk[i]) * lk[i]
        up /= np.linalg.norm(up)
        u, v = up, np.cross(lk[i], up)
        R[i], t[i] = look_at(pos[i], lk[i], np.cos(twist[i]) * u + np.sin(twist[i]) * v)
    return Trajectory(R, t, pos, err, {}, style=style)


def _smooth_noise(rng, n: int, amp: float, sigma: float) -> np.ndarray:
    x = gaussian_filter1d(rng.standard_normal((n, 3)), sigma, axis=0, mode="nearest")
    return amp * x / (x.std() + 1e-12)


def _keep_inside(traj: Trajectory, phantom: Phantom, margin_mm: float = CAMERA_MARGIN_MM,
                 strict: bool = False):
    """Pull any camera centre that pokes through the wall (tight bends) back towards the lumen.

    The correction moves the camera along the negative viewing direction, as a scope tip that
    touches the wall springs back; frames are fixed one by one until all are inside. With
    ``strict`` (a scope of radius ``margin_mm``), centres closer than ``margin_mm`` to the wall
    are instead pushed along the wall's normal until the whole tip is clear of it (the least
    correction: pulling back along the view would take the tip out of a flat calyx it can
    sweep). Raises RuntimeError when a camera stays outside the lumen (or, strict, too close).
    """
    for _ in range(0 if strict else 20):
        bad = ~phantom.inside(traj.position_mm, margin_mm)
        if not bad.any():
            return
        look = traj.R[bad, 2]
        traj.position_mm[bad] -= 0.3 * look
        traj.t[bad] = -np.einsum("nij,nj->ni", traj.R[bad], traj.position_mm[bad])
    if strict:
        for _ in range(60):
            bad = ~phantom.inside(traj.position_mm, margin_mm)
            if not bad.any():
                return
            p = traj.position_mm[bad]
            c = phantom.clearance(p)           # to the wall or a stone, whichever is nearer
            h = 0.05
            grad = np.stack([(phantom.clearance(p + h * e) - phantom.clearance(p - h * e)) / (2 * h)
                             for e in np.eye(3)], axis=1)
            grad /= np.linalg.norm(grad, axis=1, keepdims=True) + 1e-12
            # half steps: a full one overshoots the medial ridge of a narrow lumen and swings
            traj.position_mm[bad] = p + grad * (0.5 * (margin_mm + 0.05 - c))[:, None]
            traj.t[bad] = -np.einsum("nij,nj->ni", traj.R[bad], traj.position_mm[bad])
        bad = ~phantom.inside(traj.position_mm, margin_mm * 0.95)
        if bad.any():
            raise RuntimeError(f"{bad.sum()} camera positions closer than {margin_mm} mm to the wall")
        return
    bad = ~phantom.inside(traj.position_mm, 0.0)
    if bad.any():
        raise RuntimeError(f"{bad.sum()} camera positions outside the lumen")


def calyx_of_points(anat: Anatomy, pts: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n,) label of the minor calyx region containing each point, 0 elsewhere."""
    _, labels = anat.sdf_and_labels(pts)
    labels = labels.astype(int)
    labels[labels <= 1] = 0
    return labels


def trainee_intents(anat: Anatomy, rng: np.random.Generator, p_glance: float = 0.25) -> dict[int, str]:
    """Skip 0–2 calyces, glance into some of the rest, visit the others (at least two)."""
    labels = list(dict.fromkeys(c.label for c in anat.calyces))   # one per calyx label
    n = len(labels)
    intents = {lab: "visit" for lab in labels}
    order = rng.permutation(labels)
    n_skip = int(rng.integers(0, min(2, n - 2) + 1))
    for lab in order[:n_skip]:
        intents[int(lab)] = "skip"
    for lab in order[n_skip:]:
        if rng.random() < p_glance and sum(v == "visit" for v in intents.values()) > 2:
            intents[int(lab)] = "glance"
    return intents
