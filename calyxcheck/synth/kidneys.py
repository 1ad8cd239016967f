"""Generated collecting systems as varied as real ones: the ``varied`` anatomy family.

The classic family (:mod:`calyxcheck.synth.anatomy`) has 5-9 simple cups on tube-like
infundibula at the ends of 2-3 major calyces. Real collecting systems differ, and this family
draws what the endourological anatomy literature reports (references in
``environment-notes.md``, "The varied anatomy family"):

* **pelvis type**, after Sampaio and Mandarim-de-Lacerda's classification of 140 casts, with
  their frequencies: A1 (45 %) two major calyces, the mid-zone calyces draining into one of
  them; A2 (17 %) two major calyces and crossed mid-zone calyces, one into each; B1 (22 %) a
  third, middle major calyx drains the mid-zone; B2 (16 %) mid-zone minor calyces open straight
  into the pelvis;
* **7-13 minor calyces**, with the mid-zone's 1-3 (or a middle major's share) pointing to the
  lateral border in an anterior and a posterior row;
* **compound calyces** (fused papillae, mostly at the poles): a polar group's first calyx is
  compound with probability ``p_compound``, any other with ``p_compound / 6``; it drains two
  papillae (or three, one in five), each with its own cup, blended into one calyx, one label;
* **infundibula 2-8 mm wide** (a normal distribution around 5 mm, s.d. 1.4 mm, cut at the ends:
  one in seven is narrower than a 3 mm scope needs) **and 3-20 mm long**, drawn independently
  of each other;
* **wide pelves**: a pelvis 12-22 mm across (the classic family's is 13-16 mm).

Every random draw derives from the seed; a seed's anatomy is the same on every machine.
"""

from __future__ import annotations

import numpy as np

from .anatomy import (PELVIS_LABEL, Anatomy, AnatomyParams, Branch, Cup, Lobe, _rotate_towards,
                      _unit, bezier, clearances, pelvis_and_ureter)

#: Sampaio's pelvis types and their frequencies among 140 casts (they sum to 1).
SAMPAIO_TYPES = {"A1": 0.45, "A2": 0.17, "B1": 0.22, "B2": 0.16}

#: The varied family's parameters (the ``paper`` and ``varied`` presets).
VARIED = AnatomyParams(n_minor=(7, 13), n_major=(2, 3), cup_radius=(3.5, 6.0),
                       infundibulum_radius=(1.0, 4.0), calyx_depth=(3.0, 20.0),
                       p_hard_to_reach=0.5, family="varied")

INFUNDIBULUM_WIDTH_MM = (5.0, 1.4)     # mean, s.d. of the (cut) normal distribution of widths
PELVIS_RADIUS_MM = (6.0, 11.0)
P_COMPOUND = 0.5
SPLIT_AT = 4            # a polar group of this many calyces or more drains through branches
CANDIDATES = 8          # places drawn per round for one calyx
ROUNDS = 5


def generate_varied(seed: int, prm: AnatomyParams = VARIED, max_tries: int = 200) -> Anatomy:
    """A varied collecting system, deterministic per seed (see the module docstring).

    The pelvis type and the number of calyces are drawn once, and so is each calyx's size in
    an attempt; only where things go is drawn again until every calyx keeps ``min_wall_mm`` of
    tissue to the others. (Drawing everything again would favour the layouts that fit most
    easily: fewer, narrower calyces.) In ``prm`` the family reads ``n_minor`` (range of minor
    calyces), ``cup_radius`` (mm), ``infundibulum_radius`` (mm, where the width distribution is
    cut), ``calyx_depth`` (here the infundibulum's length, junction to cup, mm),
    ``p_hard_to_reach`` and ``min_wall_mm``. Raises RuntimeError naming the seed when no layout
    fits in ``max_tries`` attempts.
    """
    rng = np.random.default_rng(seed)
    ptype = str(rng.choice(list(SAMPAIO_TYPES), p=list(SAMPAIO_TYPES.values())))
    n_minor = int(rng.integers(prm.n_minor[0], prm.n_minor[1] + 1))
    for _ in range(max_tries):
        anatomy = _attempt(rng, prm, seed, ptype, n_minor)
        if anatomy is not None:
            return anatomy
    raise RuntimeError(f"no valid {ptype} anatomy with {n_minor} calyces for seed {seed} "
                       f"after {max_tries} tries")


def _attempt(rng: np.random.Generator, prm: AnatomyParams, seed: int, ptype: str,
             n_minor: int) -> Anatomy | None:
    """One layout of a ``ptype`` system with ``n_minor`` calyces; None when a calyx found no
    room."""
    r_pelvis = rng.uniform(*PELVIS_RADIUS_MM)
    branches = pelvis_and_ureter(rng, r_pelvis, reach_mm=3.0 + 0.2 * r_pelvis)

    poles = ["upper", "middle", "lower"] if ptype == "B1" else ["upper", "lower"]
    n_mid = {"A1": int(rng.integers(1, 4)), "A2": 2, "B1": 0, "B2": int(rng.integers(1, 4))}[ptype]
    per_pole = np.full(len(poles), (n_minor - n_mid) // len(poles))
    per_pole[rng.permutation(len(poles))[: (n_minor - n_mid) % len(poles)]] += 1
    elev = {"upper": 55.0, "middle": 0.0, "lower": -55.0}
    majors: dict[str, int] = {}
    # (pole, branch index, calyces it drains, the side a divided pole's branch turned to)
    hosts: list[tuple[str, int, int, np.ndarray | None]] = []
    for pole, count in zip(poles, per_pole):
        e = np.radians(elev[pole] + rng.uniform(-10, 10))
        az = np.radians(rng.uniform(-20, 20))
        d = _unit(np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)]))
        p0 = d * r_pelvis * 0.5
        split = count >= SPLIT_AT
        p2 = p0 + d * (rng.uniform(6, 12) + (0.0 if split else 0.3 * r_pelvis))
        major = bezier(np.stack([p0, 0.5 * (p0 + p2) + rng.normal(0, 2.0, 3), p2]))
        r_major = rng.uniform(2.8, 4.0)
        branches.append(Branch(f"{pole} major", "major", PELVIS_LABEL, major,
                               np.full(len(major), r_major), parent=0))
        majors[pole] = len(branches) - 1
        if not split:
            hosts.append((pole, majors[pole], int(count), None))
            continue
        # a crowded pole divides into two (six calyces or more: three) branches, each with its
        # own group of calyces
        az0 = rng.uniform(0, 2 * np.pi)
        n_sub = 2 if count < 6 else 3
        trunk = _unit(major[-1] - major[-2])
        for j in range(n_sub):
            n_j = count // n_sub + (j < count % n_sub)
            dj = _rotate_towards(trunk, rng.uniform(35, 50), az0 + 2 * np.pi * j / n_sub)
            sub = bezier(np.stack([major[-1], major[-1] + dj * 2.0,
                                   major[-1] + dj * rng.uniform(8, 16)]))
            branches.append(Branch(f"{pole} major {'abc'[j]}", "major", PELVIS_LABEL, sub,
                                   np.full(len(sub), r_major * rng.uniform(0.75, 0.9)),
                                   parent=majors[pole]))
            hosts.append((pole, len(branches) - 1, int(n_j), _unit(dj - (dj @ trunk) * trunk)))

    label = PELVIS_LABEL + 1
    named = {pole: 0 for pole in poles}
    hard_left = rng.random() < prm.p_hard_to_reach     # one lower-pole calyx turns back
    for pole, mi, count, side in hosts:
        line = branches[mi].centerline
        major_dir = _unit(line[-1] - line[-2])
        hard_slot = pole == "lower" and hard_left
        hard_left = hard_left and not hard_slot
        if side is None:        # a crown all round the major's end
            azimuths = rng.uniform(0, 2 * np.pi) + np.arange(count) * 2 * np.pi / max(count, 1)
        else:                   # a branch's group fans out away from its sibling branch
            azimuths = np.linspace(-1.0, 1.0, count) * np.radians(min(100.0, 60.0 * (count - 1)))
        for k in range(count):
            named[pole] += 1
            compound_p = P_COMPOUND if named[pole] == 1 else P_COMPOUND / 6
            hard = hard_slot and k == 0
            br = _place(rng, prm, branches, f"{pole}-{named[pole]}", label, mi, compound_p,
                        lambda: _polar_calyx(rng, branches[mi], major_dir, azimuths[k], hard, side))
            if br is None and hard:     # no room to turn back (a wide pelvis): a plain calyx
                hard = False
                br = _place(rng, prm, branches, f"{pole}-{named[pole]}", label, mi, compound_p,
                            lambda: _polar_calyx(rng, branches[mi], major_dir, azimuths[k], hard,
                                                 side))
            if br is None:
                return None
            label += 1
    # the mid-zone: on one major (A1), one on each (A2), or straight off the pelvis (B2)
    if n_mid:
        hosts = {"A1": [majors[str(rng.choice(["upper", "lower"]))]] * n_mid,
                 "A2": [majors["upper"], majors["lower"]],
                 "B2": [0] * n_mid}[ptype]
        rows = rng.permutation([-1.0, 1.0, -1.0])[:n_mid] if n_mid < 3 else np.array([-1.0, 1.0, 0.0])
        for k, (host, row) in enumerate(zip(hosts, rows)):
            br = _place(rng, prm, branches, f"middle-{k + 1}", label, host, P_COMPOUND / 6,
                        lambda: _midzone_calyx(rng, branches[host], r_pelvis, row))
            if br is None:
                return None
            label += 1

    anatomy = Anatomy(branches, seed, pelvis_type=ptype)
    lo, hi = anatomy.bbox()
    if np.any(hi - lo > 150.0):
        return None
    return anatomy


def _place(rng, prm: AnatomyParams, branches: list[Branch], name: str, label: int, parent: int,
           compound_p: float, centreline) -> Branch | None:
    """Draw a calyx's size once, then where it goes from ``centreline()`` (root, base
    direction, direction, hard); append and return it, or None when no place fits.

    Places are drawn CANDIDATES at a time and the one with the most tissue to the rest is
    kept if it keeps ``min_wall_mm``: a calyx that takes the roomiest of a few places leaves
    room for its siblings, where the first place that fits often blocks them. (Within 25
    attempts, first fit laid out 8 of 24 seeds and the roomiest of 8 alone 11; with the longer
    junction of wide infundibula and a plain calyx where a turned-back one has no room, 20,
    and every one of seeds 0-39 within the 200 attempts.) At most ROUNDS rounds."""
    size = dict(r_cup=rng.uniform(*prm.cup_radius), r_inf=_infundibulum_radius(rng, prm),
                length=rng.uniform(*prm.calyx_depth), compound=rng.random() < compound_p,
                three=rng.random() < 0.2)
    for _ in range(ROUNDS):
        best, best_gap = None, -np.inf
        for _ in range(CANDIDATES):
            root, base_dir, d, hard = centreline()
            br = _make_calyx(rng, root, base_dir, d, hard, label, parent, name, **size)
            gap = min(clearances(br, branches))
            if gap > best_gap:
                best, best_gap = br, gap
        if best_gap >= prm.min_wall_mm:
            branches.append(best)
            return best
    return None


def _polar_calyx(rng, major: Branch, major_dir: np.ndarray, azimuth: float, hard: bool,
                 side: np.ndarray | None = None):
    """Root, base direction and direction of a calyx at the end of a polar (or middle) major.

    ``azimuth`` (rad) is around the major's end direction; with ``side`` (a unit vector across
    it) it is measured from ``side``, otherwise from an arbitrary reference."""
    angle = rng.uniform(105, 125) if hard else rng.uniform(20 if side is None else 30, 75)
    az = azimuth + rng.normal(0, 0.3)
    if side is None:
        d = _rotate_towards(major_dir, angle, az)
    else:
        side = _unit(side - (side @ major_dir) * major_dir)
        across = np.cos(az) * side + np.sin(az) * np.cross(major_dir, side)
        d = _unit(np.cos(np.radians(angle)) * major_dir + np.sin(np.radians(angle)) * across)
    back = rng.uniform(0.0, 5.0 if side is None else 2.0)   # junctions spread along the end
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(major.centerline, axis=0), axis=1))])
    root = major.centerline[int(np.searchsorted(s, s[-1] - back).clip(0, len(s) - 1))]
    return root, major_dir, d, hard


def _midzone_calyx(rng, host: Branch, r_pelvis: float, row: float):
    """Root, base direction and direction of a mid-zone calyx: towards the lateral border (+x)
    in the anterior (row +1) or posterior (-1) row, from a third to two thirds along its major,
    or from the pelvis's wall."""
    lateral = _unit(np.array([1.0, row * np.tan(np.radians(rng.uniform(20, 45))),
                              np.tan(np.radians(rng.uniform(-15, 15)))]))
    if host.kind == "pelvis":
        root = host.centerline.mean(axis=0) + lateral * r_pelvis * 0.5
    else:
        root = host.centerline[int(rng.uniform(0.3, 0.65) * (len(host.centerline) - 1))]
    return root, lateral, _rotate_towards(lateral, rng.uniform(0, 15), rng.uniform(0, 2 * np.pi)), False


def _infundibulum_radius(rng, prm: AnatomyParams) -> float:
    """Half a width drawn from INFUNDIBULUM_WIDTH_MM, cut at 2 * ``infundibulum_radius``."""
    lo, hi = prm.infundibulum_radius
    for _ in range(100):
        w = rng.normal(*INFUNDIBULUM_WIDTH_MM)
        if 2 * lo <= w <= 2 * hi:
            return w / 2
    return float(np.clip(w / 2, lo, hi))


def _make_calyx(rng, root: np.ndarray, base_dir: np.ndarray, d: np.ndarray, hard: bool,
                label: int, parent: int, name: str, r_cup: float, r_inf: float, length: float,
                compound: bool, three: bool) -> Branch:
    """A minor calyx: an infundibulum (radius ``r_inf``, ``length`` mm) from ``root`` along
    ``d`` and its cup (radius ``r_cup`` mm; compound: two papillae, ``three``: three)."""
    if hard:
        # turns back: along the major first, then through > 100° on a bend the tip can follow
        c1 = root + base_dir * 4.0
        ctrl = np.stack([root, c1, c1 + d * 3.0, root + base_dir * 2.0 + d * max(length, 6.0)])
    else:
        ctrl = np.stack([root, root + base_dir * 2.0 + d * 1.0, root + d * (length + 2.0)])
    line = bezier(ctrl)
    axis = _unit(line[-1] - line[-3])
    center = line[-1] + axis * 0.8 * r_cup
    pap_r = rng.uniform(0.45, 0.6) * r_cup
    lobes = []
    if compound:
        u = _unit(np.cross(axis, rng.normal(size=3)))
        for j in range(2 if three else 1):
            side = u if j == 0 else -u              # papillae side by side, in one row
            r_l = r_cup * rng.uniform(0.7, 0.9)
            c_l = center + side * r_cup * rng.uniform(0.8, 1.0) + axis * r_cup * rng.uniform(-0.2, 0.3)
            ax_l = _unit(c_l - line[-1])
            p_l = rng.uniform(0.45, 0.6) * r_l
            lobes.append(Lobe(c_l, r_l, c_l + ax_l * (r_l + 0.45 * p_l), p_l))
    cup = Cup(center, axis, r_cup, center + axis * (r_cup + 0.45 * pap_r), pap_r, lobes)
    radius = np.linspace(r_inf * 1.1, r_inf, len(line))
    return Branch(name, "minor", label, line, radius, parent=parent, cup=cup, hard_to_reach=hard)
