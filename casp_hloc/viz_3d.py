"""A COLMAP model, its cameras and localized queries as one self-contained HTML file.

    python -m casp_hloc.viz_3d --model outputs/sfm --output outputs/sfm/model.html \\
        [--poses outputs/poses.txt] [--max_points 200000]

The page needs nothing else (no network, no plotting package): the points (coloured as in the
model), the database cameras (grey frusta) and the localized queries of a poses file (red
frusta, hloc's ``name qw qx qy qz tx ty tz``) are embedded as JSON and drawn on a canvas. Drag
to orbit, shift-drag or right-drag to pan, wheel to zoom, double-click to reset. hloc's notebooks
do the same with ``viz_3d`` (plotly); ``reconstruct``, ``triangulation`` and the pipelines'
models open here directly.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from . import colmap
from .utils import io
from .utils.cli import print_main, run as run_cli_main
from .utils.poses import qvec_to_rotmat, read_poses

logger = logging.getLogger("casp_hloc")

MAX_POINTS = 200_000  # points drawn (a random subset above this, fixed seed)


def scene_data(model, poses: dict | None = None, max_points: int = MAX_POINTS,
               seed: int = 0) -> dict:
    """The JSON the page draws: ``points`` (P, 6) xyz + RGB, ``cameras`` (name, centre,
    world-from-camera rotation rows, image width / height, focal, ``query``)."""
    m = model if isinstance(model, colmap.SfMModel) else colmap.read_model(model,
                                                                           with_points2D=False)
    xyz = np.asarray(m.xyz, np.float64).reshape(-1, 3)
    rgb = (np.asarray(m.colors).reshape(-1, 3) if m.colors is not None
           else np.full((len(xyz), 3), 160))
    if len(xyz) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(xyz), max_points, replace=False))
        xyz, rgb = xyz[keep], rgb[keep]
    cameras = []
    for im in sorted(m.images.values(), key=lambda im: im.name):
        if im.registered:
            cameras.append(_camera(im.name, im.R, im.t, m.cameras[im.camera_id], False))
    by_name = {im.name: im for im in m.images.values()}
    for name, (qvec, t) in sorted((poses or {}).items()):
        cam = by_name[name].camera_id if name in by_name else None
        intr = m.cameras[cam] if cam is not None else next(iter(m.cameras.values()), None)
        cameras.append(_camera(name, qvec_to_rotmat(qvec), np.asarray(t, float), intr, True))
    return {"points": np.round(np.concatenate([xyz, rgb], 1), 4).tolist(), "cameras": cameras,
            "num_points_model": int(len(m.xyz)), "view": _initial_view(xyz, cameras)}


def _initial_view(xyz: np.ndarray, cameras: list[dict]) -> dict:
    """Where the page first looks from: behind the cameras, along their mean viewing direction,
    far enough to hold the points' bulk and every camera."""
    centers = np.array([c["center"] for c in cameras]).reshape(-1, 3)
    bulk = xyz if len(xyz) else centers
    ctr = np.median(bulk, 0) if len(bulk) else np.zeros(3)
    spread = float(np.percentile(np.linalg.norm(bulk - ctr, axis=1), 90)) if len(bulk) else 1.0
    if cameras:  # the mean camera orientation (nearest rotation), as world -> view
        mean = np.mean([np.asarray(c["R"]).T for c in cameras], 0)
        u, _, vt = np.linalg.svd(mean)
        rot = u @ vt if np.linalg.det(u @ vt) > 0 else u @ np.diag([1, 1, -1]) @ vt
        reach = float(np.max(np.linalg.norm(centers - ctr, axis=1)))
    else:
        rot, reach = np.eye(3), 0.0
    radius = max(spread, 1e-6)
    return {"center": ctr.tolist(), "rotation": np.round(rot, 6).tolist(), "radius": radius,
            "dist": 1.2 * reach + 2.5 * radius, "frustum": 0.1 * max(radius, reach)}


def _camera(name: str, R: np.ndarray, t: np.ndarray, intr: dict | None, query: bool) -> dict:
    R = np.asarray(R, float)
    w, h = (int(intr["width"]), int(intr["height"])) if intr else (4, 3)
    f = float(intr["params"][0]) if intr else 3.0
    return {"name": name, "center": np.round(-R.T @ t, 6).tolist(),
            "R": np.round(R.T, 6).tolist(), "w": w, "h": h, "f": f, "query": query}


def main(model: Path, output: Path, poses: Path | None = None, max_points: int = MAX_POINTS,
         title: str | None = None) -> Path:
    """Write the page of ``model`` (a model directory or a ``pycolmap.Reconstruction``) and
    the queries of ``poses`` (optional poses file) to ``output``; returns ``output``."""
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    data = scene_data(model, read_poses(poses) if poses is not None else None, max_points)
    name = (model.path or "model") if isinstance(model, colmap.SfMModel) else model
    title = title or f"{name} ({data['num_points_model']} points, "\
                     f"{sum(not c['query'] for c in data['cameras'])} cameras)"
    page = _PAGE.replace("__TITLE__", json.dumps(str(title))[1:-1].replace("<", "&lt;"))
    page = page.replace("__DATA__", json.dumps(data, separators=(",", ":")).replace("</", "<\\/"))
    out = io.write_text(output, page)
    logger.info("Wrote %s: %d of %d points, %d cameras, %d queries.", out, len(data["points"]),
                data["num_points_model"], sum(not c["query"] for c in data["cameras"]),
                sum(c["query"] for c in data["cameras"]))
    return out


_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>__TITLE__</title>
<style>html,body{margin:0;height:100%;background:#111;color:#ddd;font:13px sans-serif;overflow:hidden}
#info{position:absolute;left:8px;top:6px;pointer-events:none}canvas{display:block}</style></head>
<body><div id="info">__TITLE__<br>drag: orbit, shift/right-drag: pan, wheel: zoom,
double-click: reset; grey: database cameras, red: queries</div><canvas id="c"></canvas>
<script>
const D = __DATA__;
const cv = document.getElementById("c"), g = cv.getContext("2d");
const P = D.points, C = D.cameras;
// the first view (computed with the data): behind the cameras, along their mean direction
const V = D.view, ctr = V.center, rad = V.radius;
let M, dist, pan;  // M: world -> view rotation (x right, y down, z forward, as a camera)
function reset() { M = V.rotation.map(r => r.slice()); dist = V.dist; pan = [0, 0]; draw(); }
function turn(ax, ay) {  // rotate the view about its own y (ay) and x (ax) axes
  const c = Math.cos(ay), s = Math.sin(ay), d = Math.cos(ax), e = Math.sin(ax);
  const Ry = [[c, 0, s], [0, 1, 0], [-s, 0, c]], Rx = [[1, 0, 0], [0, d, -e], [0, e, d]];
  const mul = (A, B) => A.map(r => [0, 1, 2].map(j => r[0]*B[0][j] + r[1]*B[1][j] + r[2]*B[2][j]));
  M = mul(mul(Rx, Ry), M);
}
function view(p) {
  const x = p[0]-ctr[0], y = p[1]-ctr[1], z = p[2]-ctr[2];
  return [M[0][0]*x + M[0][1]*y + M[0][2]*z + pan[0], M[1][0]*x + M[1][1]*y + M[1][2]*z + pan[1],
          M[2][0]*x + M[2][1]*y + M[2][2]*z + dist];
}
function draw() {
  cv.width = innerWidth; cv.height = innerHeight;
  const W = cv.width, H = cv.height, F = 0.9 * Math.min(W, H);
  g.fillStyle = "#111"; g.fillRect(0, 0, W, H);
  const img = g.getImageData(0, 0, W, H), px = img.data, depth = new Float32Array(W * H).fill(1e30);
  for (const p of P) {
    const v = view(p); if (v[2] <= 1e-3 * rad) continue;
    const u = Math.round(W / 2 + F * v[0] / v[2]), w = Math.round(H / 2 + F * v[1] / v[2]);
    for (let dy = 0; dy < 2; dy++) for (let dx = 0; dx < 2; dx++) {
      const a = u + dx, b = w + dy; if (a < 0 || b < 0 || a >= W || b >= H) continue;
      const i = b * W + a; if (v[2] >= depth[i]) continue;
      depth[i] = v[2]; px[4*i] = p[3]; px[4*i+1] = p[4]; px[4*i+2] = p[5]; px[4*i+3] = 255;
    }
  }
  g.putImageData(img, 0, 0);
  const s = V.frustum;
  for (const c of C) {  // a frustum: the centre and the image corners at depth s
    const corners = [[0,0],[c.w,0],[c.w,c.h],[0,c.h]].map(([x, y]) => {
      const d = [(x - c.w/2) / c.f * s, (y - c.h/2) / c.f * s, s];
      return [0,1,2].map(k => c.center[k] + c.R[k][0]*d[0] + c.R[k][1]*d[1] + c.R[k][2]*d[2]);
    });
    const q = [c.center, ...corners].map(view);
    if (q.some(v => v[2] <= 1e-3 * rad)) continue;
    const s2 = q.map(v => [W / 2 + F * v[0] / v[2], H / 2 + F * v[1] / v[2]]);
    g.strokeStyle = c.query ? "#ff3030" : "#b0b0b0"; g.lineWidth = c.query ? 2 : 1;
    g.beginPath();
    for (let k = 1; k <= 4; k++) { g.moveTo(s2[0][0], s2[0][1]); g.lineTo(s2[k][0], s2[k][1]); }
    g.moveTo(s2[1][0], s2[1][1]); for (const k of [2, 3, 4, 1]) g.lineTo(s2[k][0], s2[k][1]);
    g.stroke();
  }
}
let drag = null;
cv.addEventListener("mousedown", e => { drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2}; });
addEventListener("mouseup", () => { drag = null; });
addEventListener("mousemove", e => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y; drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) { pan[0] += dx * dist / 900; pan[1] += dy * dist / 900; }
  else { turn(-dy * 0.01, dx * 0.01); }
  draw();
});
cv.addEventListener("contextmenu", e => e.preventDefault());
cv.addEventListener("wheel", e => { e.preventDefault(); dist *= Math.exp(e.deltaY * 0.001); draw(); },
                    {passive: false});
cv.addEventListener("dblclick", reset);
addEventListener("resize", draw);
reset();
</script></body></html>
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.viz_3d",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="COLMAP model directory")
    parser.add_argument("--output", type=Path, required=True, help="HTML file to write")
    parser.add_argument("--poses", type=Path, default=None,
                        help="localized queries (hloc poses file), drawn in red")
    parser.add_argument("--max_points", type=int, default=MAX_POINTS,
                        help="points drawn (a fixed random subset above), default %(default)s")
    parser.add_argument("--title", default=None, help="page title")
    return parser


def cli(argv=None) -> Path:
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
