"""Draw the workflow's rule graph (``snakemake --rulegraph``) as a PNG, without Graphviz.

Snakemake prints the graph in DOT; Graphviz's ``dot`` is not among the project's dependencies,
so this lays the rules out in layers (a rule one layer below the deepest rule it reads from),
orders each layer by the mean position of its rules' inputs, and draws boxes and arrows with
OpenCV. The target rule ``all`` is left out (it reads everything), and so is an edge that a
longer path already implies (the transitive reduction: ``mesh`` feeds ``visibility`` directly,
but the picture shows it through ``reconstruct``, ``register`` and ``localize``). Rules whose
outputs are final (nothing reads them but ``all``) are drawn with a heavier frame.

    .venv/bin/python tools/rulegraph.py --configfile data/demo/config.yaml --out docs/rulegraph.png
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]

# stage of each rule -> its fill colour (BGR); rules not listed are grey
STAGES = {
    "inputs": (["frames", "calibrate", "mesh"], (230, 214, 190)),
    "reference (stage 1)": (["reconstruct", "register", "accuracy"], (190, 220, 245)),
    "queries (stage 2)": (["localize", "visibility", "visitation", "qa", "evaluate"],
                          (200, 235, 205)),
    "cohort": (["thresholds", "cohort", "summary", "video_report", "cohort_report"],
               (225, 205, 235)),
}


def rule_graph(configfile: Path, config: list[str]) -> tuple[list[str], list[tuple[str, str]]]:
    """The rules and the (from, to) edges of ``snakemake --rulegraph``."""
    cmd = [str(Path(sys.executable).parent / "snakemake"), "--rulegraph", "--nolock",
           "--configfile", str(configfile)]
    if config:
        cmd += ["--config", *config]
    dot = subprocess.run(cmd, cwd=REPO, check=True, capture_output=True, text=True).stdout
    names = dict(re.findall(r'^\s*(\d+)\[label = "([^"]+)"', dot, flags=re.M))
    edges = [(names[a], names[b]) for a, b in re.findall(r"^\s*(\d+) -> (\d+)", dot, flags=re.M)]
    return list(names.values()), edges


def transitive_reduction(edges: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """The edges (a, b) of an acyclic graph with no other path from a to b."""
    succ: dict[str, set[str]] = {}
    for a, b in edges:
        succ.setdefault(a, set()).add(b)

    def reach(a: str, skip: tuple[str, str]) -> set[str]:
        seen, todo = set(), [a]
        while todo:
            x = todo.pop()
            for y in succ.get(x, ()):
                if (x, y) != skip and y not in seen:
                    seen.add(y)
                    todo.append(y)
        return seen

    return [(a, b) for a, b in edges if b not in reach(a, (a, b))]


def layout(rules: list[str], edges: list[tuple[str, str]], drawn: list[tuple[str, str]]):
    """Layers by longest path over ``edges`` (a rule one layer below the deepest rule it
    reads); each edge of ``drawn`` that spans several layers gets a waypoint in every layer
    between, so that it runs beside the boxes, not through them; each layer is ordered by two
    barycentre sweeps. Returns (rule or waypoint -> (layer, position), the drawn edges as
    node paths); waypoints are named ``(a, b, layer)``."""
    preds = {r: [a for a, b in edges if b == r] for r in rules}
    layer: dict = {}

    def depth(r: str) -> int:
        if r not in layer:
            layer[r] = 1 + max((depth(p) for p in preds[r]), default=-1)
        return layer[r]

    for r in rules:
        depth(r)
    paths, up = [], {}
    for a, b in drawn:
        path = [a, *[(a, b, k) for k in range(layer[a] + 1, layer[b])], b]
        for x, y in zip(path, path[1:]):
            up.setdefault(y, []).append(x)
        for w in path[1:-1]:
            layer[w] = w[2]
        paths.append(path)
    layers: dict[int, list] = {}
    for node in layer:
        layers.setdefault(layer[node], []).append(node)
    pos = {n: float(i) for ns in layers.values() for i, n in enumerate(ns)}
    for _ in range(3):
        for k in sorted(layers)[1:]:
            layers[k].sort(key=lambda n: np.mean([pos[p] for p in up[n]]) if up.get(n)
                           else pos[n])
            for i, n in enumerate(layers[k]):
                pos[n] = float(i)
    where = {n: (layer[n], pos[n] - (len(layers[layer[n]]) - 1) / 2) for n in layer}
    return where, paths


def draw(rules, paths, where, out: Path) -> None:
    """Boxes top to bottom by layer, each edge a polyline through its waypoints ending in an
    arrow at the reading rule, and a legend."""
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1
    box_w, box_h, gap_x, gap_y = 150, 36, 30, 58
    n_layers = 1 + max(l for l, _ in where.values())
    lo = min(p for _, p in where.values())
    hi = max(p for _, p in where.values())
    legend_w = 230
    W = int((hi - lo) * (box_w + gap_x) + box_w + 2 * gap_x + legend_w)
    H = int(n_layers * (box_h + gap_y) + gap_y)
    img = np.full((H, W, 3), 255, np.uint8)

    def centre(n):
        layer, p = where[n]
        return (gap_x + box_w / 2 + (p - lo) * (box_w + gap_x),
                gap_y / 2 + layer * (box_h + gap_y) + box_h / 2)

    colour = {r: c for rs, c in STAGES.values() for r in rs}
    final = {r for r in rules if not any(path[0] == r for path in paths)}
    grey = (150, 150, 150)
    for path in paths:
        pts = []
        for k, n in enumerate(path):
            x, y = centre(n)
            if k == 0:
                pts.append((x, y + box_h / 2))
            elif k == len(path) - 1:
                pts.append((x, y - box_h / 2))
            else:                                  # through the waypoint's layer, upright
                pts += [(x, y - box_h / 2), (x, y + box_h / 2)]
        pts = [(int(round(x)), int(round(y))) for x, y in pts]
        for p0, p1 in zip(pts[:-2], pts[1:-1]):
            cv2.line(img, p0, p1, grey, 1, cv2.LINE_AA)
        p0, p1 = pts[-2], pts[-1]
        cv2.arrowedLine(img, p0, p1, grey, 1, cv2.LINE_AA,
                        tipLength=12 / max(1.0, float(np.hypot(p1[0] - p0[0], p1[1] - p0[1]))))
    for r in rules:
        x, y = centre(r)
        tl = (int(x - box_w / 2), int(y - box_h / 2))
        br = (int(x + box_w / 2), int(y + box_h / 2))
        cv2.rectangle(img, tl, br, colour.get(r, (225, 225, 225)), -1, cv2.LINE_AA)
        cv2.rectangle(img, tl, br, (60, 60, 60), 3 if r in final else 1, cv2.LINE_AA)
        (tw, th), _ = cv2.getTextSize(r, font, scale, thick)
        cv2.putText(img, r, (int(x - tw / 2), int(y + th / 2)), font, scale, (20, 20, 20), thick,
                    cv2.LINE_AA)
    lx, ly = W - legend_w + 15, gap_y // 2
    for name, (_, c) in STAGES.items():
        cv2.rectangle(img, (lx, ly), (lx + 22, ly + 16), c, -1)
        cv2.rectangle(img, (lx, ly), (lx + 22, ly + 16), (60, 60, 60), 1)
        cv2.putText(img, name, (lx + 30, ly + 13), font, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
        ly += 26
    cv2.putText(img, "heavy frame: a final output", (lx, ly + 13), font, 0.45, (20, 20, 20), 1,
                cv2.LINE_AA)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise OSError(f"{out}: cannot write the picture")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configfile", type=Path, required=True,
                    help="a cohort's config.yaml (its sheets must exist)")
    ap.add_argument("--config", nargs="*", default=[],
                    help="overrides passed on to snakemake --config")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "rulegraph.png")
    args = ap.parse_args()
    rules, edges = rule_graph(args.configfile, args.config)
    rules = [r for r in rules if r != "all"]
    edges = [(a, b) for a, b in edges if "all" not in (a, b)]
    where, paths = layout(rules, edges, transitive_reduction(edges))
    draw(rules, paths, where, args.out)
    print(f"{len(rules)} rules, {len(edges)} edges -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
