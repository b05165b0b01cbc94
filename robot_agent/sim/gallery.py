"""Write docs/gallery/*.png: what the robot's camera sees in the simulator.

Frames are the camera's own 336x188 images (noise-free renders of the
CameraFrame the driver returns): the straw path from the start, the road edge
and its ditch, a tree at the road edge, the depth image, the same view "two
months later", plus a chase view of the car and a map of the course.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import mujoco
import numpy as np

from .course import FAMILIES, Appearance, ground_texture
from .driver import SimDriver
from .scenarios import place_on_course

DEFAULT_OUT = Path("docs") / "gallery"  # run from the checkout: the docs' gallery


def _bgr(rgb: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(rgb[:, :, ::-1])


def depth_colormap(depth: np.ndarray, max_m: float = 15.0) -> np.ndarray:
    """Turbo colour map of a depth image (RGB), black where there is no return."""
    v = np.clip(depth / max_m * 255.0, 0, 255).astype(np.uint8)
    col = cv2.applyColorMap(v, cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
    col[depth <= 0] = 0
    return col


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (8 + 7 * len(text), 16), (0, 0, 0), -1)
    cv2.putText(out, text, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def course_map(drv: SimDriver, scale: float = 0.1, *, chords: bool = False) -> np.ndarray:
    """The ground texture from above (north up), start and goals marked, obstacles
    in their colours; ``chords``: the straight lines from the start to the 25/45 m goals."""
    c = drv.course
    tex = ground_texture(c, drv.appearance)
    k = c.params.texel / scale
    img = cv2.resize(tex, None, fx=k, fy=k, interpolation=cv2.INTER_AREA)
    for t in c.trees:
        x, y = (t.x - c.x0) / scale, (t.y - c.y0) / scale
        cv2.circle(img, (int(x), int(y)), max(4, int(t.radius / scale)), (40, 25, 10), -1)
    for o in c.obstacles:
        pts = ((o.footprint() - (c.x0, c.y0)) / scale).astype(np.int32)
        cv2.fillPoly(img, [pts], tuple(int(255 * v) for v in o.rgb))
    for dist, col in ((0.0, (255, 255, 255)), (15.0, (255, 60, 60)), (25.0, (255, 160, 0)), (45.0, (255, 255, 0))):
        x, y = (c.point_along(dist) - (c.x0, c.y0)) / scale
        cv2.circle(img, (int(x), int(y)), 6, col, 2)
        if chords and dist > 20:  # the straight line a terrain-blind planner drives
            x0, y0 = (np.zeros(2) - (c.x0, c.y0)) / scale
            cv2.line(img, (int(x0), int(y0)), (int(x), int(y)), col, 1, cv2.LINE_AA)
    return np.flipud(img).copy()


def test_family_sheet(seeds=(4000, 4001, 4002), scale: float = 0.08) -> np.ndarray:
    """Three courses of the v2 benchmark's test family: each one's map (obstacles
    in their colours, the straight lines to the 25 m and 45 m goals) over two
    camera frames (before its first two obstacles)."""
    panels = []
    for seed in seeds:
        drv = SimDriver(world_seed=seed, course_params=FAMILIES["test"])
        try:
            c = drv.course
            m = course_map(drv, scale=scale, chords=True)
            frames = []
            for o in c.obstacles[:2]:
                s, _ = c.frenet(o.x, o.y)
                place_on_course(drv, float(s) - 3.5, 0.0)
                frames.append(_label(drv.render_view()[0], f"{o.kind} at {float(s):.0f} m"))
            while len(frames) < 2:
                frames.append(np.zeros((188, 336, 3), np.uint8))
            w = 672
            m = cv2.resize(m, (w, int(m.shape[0] * w / m.shape[1])), interpolation=cv2.INTER_AREA)
            m = _label(m, f"world {seed}: straight lines to the 25 m and 45 m goals")
            panels.append(np.vstack([m, np.hstack(frames)]))
        finally:
            drv.close()
    gap = np.full((6, panels[0].shape[1], 3), 255, np.uint8)
    return np.vstack([x for p in panels for x in (p, gap)][:-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cropnav.robot_agent.sim.gallery", description=__doc__.split("\n")[0])
    ap.add_argument("--world-seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument(
        "--test-family",
        action="store_true",
        help="write only test_family.png: three courses of the v2 benchmark's test family",
    )
    args = ap.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.test_family:
        cv2.imwrite(str(out / "test_family.png"), _bgr(test_family_sheet()))
        print(out / "test_family.png")
        return 0
    drv = SimDriver(world_seed=args.world_seed)
    c = drv.course
    shots: dict[str, np.ndarray] = {}

    drv.reset()
    rgb, depth = drv.render_view()
    shots["straw_path"] = rgb
    depth[depth > drv.sensor_params.depth_max] = 0.0  # as the driver's frames: no return
    shots["depth"] = depth_colormap(depth)

    place_on_course(drv, 20.0, 0.55, heading_offset=math.radians(35))
    shots["road_edge_ditch"] = drv.render_view()[0]

    edge = [t for t in c.trees if 8.0 < float(c.frenet(t.x, t.y)[0]) < 55.0 and abs(float(c.frenet(t.x, t.y)[1])) < 2.6]
    if edge:
        t = edge[0]
        s, d = c.frenet(t.x, t.y)
        place_on_course(drv, float(s) - 4.0, 0.35 * math.copysign(1.0, float(d)))
        shots["tree_ahead"] = drv.render_view()[0]

    # chase view: behind and above the car, at the start of the path
    drv.reset()
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (1.5, 0.0, 0.2)
    cam.distance, cam.azimuth, cam.elevation = 4.0, 15.0, -22.0
    shots["chase_view"] = drv.render_view(cam, size=(672, 376), lod=0)[0]
    drv.close()

    later = SimDriver(world_seed=args.world_seed, appearance=Appearance.two_months_later())
    shots["two_months_later"] = later.render_view()[0]
    later.close()

    for name, img in shots.items():
        cv2.imwrite(str(out / f"{name}.png"), _bgr(img))
    cv2.imwrite(str(out / "course_map.png"), _bgr(course_map(drv)))

    tiles = [
        _label(shots[k], k.replace("_", " "))
        for k in ("straw_path", "depth", "road_edge_ditch", "tree_ahead", "two_months_later")
        if k in shots
    ]
    tiles.append(_label(cv2.resize(shots["chase_view"], (336, 188), interpolation=cv2.INTER_AREA), "chase view"))
    while len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i : i + 2]) for i in range(0, len(tiles), 2)]
    sheet = np.vstack(rows)
    cv2.imwrite(str(out / "gallery.png"), _bgr(sheet))
    for p in sorted(out.glob("*.png")):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
