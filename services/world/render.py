"""Camera and bird's-eye rendering of a :class:`~services.world.sim.World`.

The camera is a pinhole at the robot's front, ``cam_height_m`` above the ground, pitched down
slightly. The ground is drawn by precomputed per-pixel rays (camera frame) that are rotated by
the ego yaw, intersected with the ground plane and looked up in a pre-rasterised top-down
texture of the map (nearest neighbour). Agents are 3D boxes (class-specific parts, colours
and proportions) projected and drawn far-to-near with PIL polygons, so nearer objects occlude
farther ones.
"""

from __future__ import annotations

import itertools
import math
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image, ImageDraw

from shared.jpeg import encode_jpeg
from shared.messages import ObjectClass

if TYPE_CHECKING:
    from services.world.sim import World

TEX_RES_M = 0.08
MARGIN_M = 40.0
SKY_TOP = np.array([110, 160, 220], dtype=np.float32)
SKY_BOTTOM = np.array([200, 220, 235], dtype=np.float32)
GRASS = (96, 118, 84)
ASPHALT = (72, 72, 76)
SIDEWALK = (168, 164, 156)
KERB = (205, 200, 190)
WHITE = (235, 235, 235)
YELLOW = (230, 190, 40)
FACADE = (128, 112, 100)

PALETTES: dict[ObjectClass, list[tuple[int, int, int]]] = {
    ObjectClass.CAR: [
        (200, 30, 30),
        (30, 60, 160),
        (225, 225, 225),
        (40, 40, 44),
        (200, 160, 20),
        (120, 120, 130),
    ],
    ObjectClass.TWO_WHEELER: [
        (240, 120, 0),
        (250, 200, 0),
        (20, 150, 60),
        (200, 0, 120),
        (0, 160, 200),
        (90, 60, 160),
    ],
    ObjectClass.PEDESTRIAN: [
        (180, 40, 40),
        (40, 90, 170),
        (60, 140, 70),
        (200, 170, 40),
        (110, 70, 150),
        (230, 110, 150),
    ],
    ObjectClass.UNKNOWN: [
        (150, 100, 50),
        (170, 120, 60),
        (120, 80, 40),
        (190, 150, 90),
        (140, 110, 70),
        (100, 70, 40),
    ],
}
EGO_COLOUR = (20, 110, 230)
BUILDING_PALETTE = [
    (150, 130, 115),
    (175, 160, 140),
    (120, 115, 125),
    (190, 175, 150),
    (140, 100, 85),
    (160, 150, 150),
]
NEAR_M = 0.15
FACES = np.array([[0, 3, 7, 4], [1, 2, 6, 5], [0, 1, 5, 4], [3, 2, 6, 7], [4, 5, 6, 7]])


def clip_near(poly: np.ndarray, f: float, cx: float, cy: float) -> list[tuple[float, float]]:
    """Clip a face (K, 3 camera coords x right, y down, z forward) to z >= NEAR_M
    (Sutherland-Hodgman) and project it, so boxes beside the camera are cut, not dropped."""
    out: list[tuple[float, float, float]] = []
    pts = [tuple(q) for q in poly.tolist()]
    for i, a in enumerate(pts):
        b = pts[(i + 1) % len(pts)]
        a_in, b_in = a[2] >= NEAR_M, b[2] >= NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), NEAR_M))
    return [(cx + f * x / z, cy + f * y / z) for x, y, z in out]


def parts(
    cls: ObjectClass, L: float, W: float, H: float, colour: tuple[int, int, int]
) -> list[tuple[float, float, float, float, float, tuple[int, int, int]]]:
    """Boxes (dx, z0, length, width, height, colour) making up one agent, in its own frame."""
    if cls == ObjectClass.CAR:
        return [
            (0.0, 0.25, L, W, 0.62 * H - 0.25, colour),
            (-0.08 * L, 0.62 * H, 0.55 * L, 0.88 * W, 0.38 * H, (50, 60, 70)),
        ]
    if cls == ObjectClass.TWO_WHEELER:
        return [
            (0.0, 0.15, L, 0.3 * W, 0.55, (45, 45, 50)),
            (-0.1 * L, 0.7, 0.35 * L, W, H - 0.7 - 0.25, colour),
            (-0.1 * L, H - 0.25, 0.25, 0.25, 0.25, (30, 30, 30)),
        ]
    if cls == ObjectClass.PEDESTRIAN:
        return [
            (0.0, 0.0, 0.6 * L, 0.7 * W, 0.48 * H, (50, 50, 70)),
            (0.0, 0.48 * H, L, W, 0.38 * H, colour),
            (0.0, 0.86 * H, 0.45 * L, 0.45 * W, 0.14 * H, (225, 185, 150)),
        ]
    return [(0.0, 0.0, L, W, H, colour)]


@dataclass(frozen=True)
class SceneState:
    """The dynamic inputs of one camera image: the camera pose and the agents' poses.

    Everything else the image shows (map texture, scenery, agent shapes and colours) is
    fixed for an episode, so a kept SceneState renders the same bytes later: the world's
    camera queryable renders past ticks from these.
    """

    tick: int
    time_s: float
    camera: tuple[float, float, float]  # x, y, yaw of the camera
    agents: tuple[np.ndarray, np.ndarray, np.ndarray]  # x, y, yaw of every agent


class Renderer:
    """Holds the map texture and per-resolution ray tables for one world."""

    def __init__(
        self,
        world: World,
        fov_deg: float = 90.0,
        cam_height_m: float = 1.2,
        pitch_deg: float = 5.0,
        max_range_m: float = 120.0,
    ) -> None:
        # a proxy, not the world itself: the world keeps its renderer, and a strong reference
        # back made a cycle that only the cyclic GC's rare full collection frees, so a world
        # that serves episodes held every past episode's ~9 MB map texture until then
        self.world = weakref.proxy(world)
        self.fov_deg = fov_deg
        self.cam_height_m = cam_height_m
        self.pitch = math.radians(pitch_deg)
        self.max_range_m = max_range_m
        self._rays: dict[tuple[int, int], tuple] = {}
        self.buildings, self.building_cols = self._make_buildings()
        self._build_texture()

    def _make_buildings(self) -> tuple[np.ndarray, np.ndarray]:
        """Scenery blocks behind urban sidewalks: (B, 6) x, y, yaw, length, depth, height.

        Drawn from their own generator (seeded from the world seed) so scenery never shifts
        the scenario's random draws; perception ignores them (they are off the road)."""
        road = self.world.road
        rng = np.random.default_rng([int(self.world.seed), 0xB1D])
        rows, cols = [], []
        for w in road.sidewalks:
            sign = 1.0 if w.side == "left" else -1.0
            s = -20.0 + float(rng.uniform(0, 6))
            while s < road.length_m + 20.0:
                length = float(rng.uniform(8.0, 18.0))
                depth = float(rng.uniform(7.0, 12.0))
                height = float(rng.uniform(5.0, 14.0))
                sc = s + length / 2
                d = w.outer_d_m + sign * (depth / 2 + 0.3)
                x, y, h = road.to_xy(np.array([sc]), np.array([d]))
                rows.append((float(x[0]), float(y[0]), float(h[0]), length, depth, height))
                cols.append(BUILDING_PALETTE[int(rng.integers(len(BUILDING_PALETTE)))])
                s += length + float(rng.uniform(0.5, 5.0))
        return np.array(rows, dtype=float).reshape(-1, 6), np.array(cols, dtype=float).reshape(
            -1, 3
        )

    # --- texture ---------------------------------------------------------------------------
    def _build_texture(self) -> None:
        road = self.world.road
        xy = road.ref_xy
        self.x0 = float(xy[:, 0].min() - MARGIN_M)
        self.y1 = float(xy[:, 1].max() + MARGIN_M)
        x1 = float(xy[:, 0].max() + MARGIN_M)
        y0 = float(xy[:, 1].min() - MARGIN_M)
        self.tw = int((x1 - self.x0) / TEX_RES_M) + 1
        self.th = int((self.y1 - y0) / TEX_RES_M) + 1
        img = Image.new("RGB", (self.tw, self.th), GRASS)
        dr = ImageDraw.Draw(img)
        s_all = np.arange(-MARGIN_M, road.length_m + MARGIN_M + 1e-9, 1.0)

        def strip(d0: float, d1: float, colour, s0: float | None = None, s1: float | None = None):
            s = s_all if s0 is None else np.linspace(s0, s1, max(2, int(abs(s1 - s0)) + 2))
            xa, ya, _ = road.to_xy(s, np.full_like(s, d0))
            xb, yb, _ = road.to_xy(s, np.full_like(s, d1))
            pts = np.concatenate([np.stack([xa, ya], 1), np.stack([xb, yb], 1)[::-1]])
            dr.polygon([self._tex(px, py) for px, py in pts], fill=colour)

        for w in road.sidewalks:
            out = w.outer_d_m + (6.0 if w.side == "left" else -6.0)
            strip(w.outer_d_m, out, FACADE)
            strip(w.inner_d_m, w.outer_d_m, SIDEWALK)
            k = 0.2 if w.side == "left" else -0.2
            strip(w.inner_d_m, w.inner_d_m + k, KERB)
        if len(self.buildings):
            from services.world.geometry import box_corners

            b = self.buildings
            for k, corners in enumerate(box_corners(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4])):
                col = tuple(int(c * 0.8) for c in self.building_cols[k])
                dr.polygon([self._tex(px, py) for px, py in corners], fill=col)
        strip(road.drivable_right_m, road.drivable_left_m, ASPHALT)
        lanes = sorted(road.lanes, key=lambda ln: ln.d_m)
        strip(lanes[0].right_m + 0.05, lanes[0].right_m + 0.2, WHITE)
        strip(lanes[-1].left_m - 0.2, lanes[-1].left_m - 0.05, WHITE)
        for a, b in itertools.pairwise(lanes):
            mid = (a.left_m + b.right_m) / 2
            if a.direction != b.direction:
                strip(mid - 0.2, mid - 0.07, YELLOW)
                strip(mid + 0.07, mid + 0.2, YELLOW)
            else:
                for s0 in np.arange(-MARGIN_M, road.length_m + MARGIN_M, 6.0):
                    strip(mid - 0.07, mid + 0.07, WHITE, s0, s0 + 3.0)
        for cw in road.crosswalks:
            d = road.drivable_right_m + 0.3
            while d + 0.5 < road.drivable_left_m:
                strip(d, d + 0.5, WHITE, cw.s_m - cw.width_m / 2, cw.s_m + cw.width_m / 2)
                d += 1.0
        self.texture = np.asarray(img, dtype=np.uint8)
        self.tex_flat = self.texture.reshape(-1, 3)

    def _tex(self, x: float, y: float) -> tuple[float, float]:
        return ((x - self.x0) / TEX_RES_M, (self.y1 - y) / TEX_RES_M)

    # --- camera ----------------------------------------------------------------------------
    def _ray_table(self, w: int, h: int):
        key = (w, h)
        if key in self._rays:
            return self._rays[key]
        f = (w / 2) / math.tan(math.radians(self.fov_deg) / 2)
        cx, cy = (w - 1) / 2, (h - 1) / 2
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        xc = (u - cx) / f  # right
        yc = (v - cy) / f  # down
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        # camera basis in the vehicle frame (forward, left, up)
        fwd = np.array([cp, 0.0, -sp])
        up = np.array([sp, 0.0, cp])
        left = np.array([0.0, 1.0, 0.0])
        d = fwd[None, None, :] - xc[..., None] * left[None, None, :] - yc[..., None] * up
        dz = d[:, 0, 2]  # the pitch axis is horizontal: ground rows depend on v only
        rows = np.flatnonzero(dz < -1e-3)
        v0 = int(rows[0]) if len(rows) else h
        t = self.cam_height_m / -d[v0:, :, 2]
        far = self.max_range_m * 4
        gx = np.clip(t * d[v0:, :, 0], -far, far).astype(np.float32).ravel()
        gy = np.clip(t * d[v0:, :, 1], -far, far).astype(np.float32).ravel()
        grad = np.clip(v[:v0, :1] / max(v0, 1), 0, 1)
        sky = (SKY_TOP[None, :] * (1 - grad) + SKY_BOTTOM[None, :] * grad).astype(np.uint8)
        sky_img = np.ascontiguousarray(np.repeat(sky[:, None, :], w, axis=1).reshape(v0, w, 3))
        table = (f, cx, cy, v0, gx, gy, sky_img, fwd, left, up)
        self._rays[key] = table
        return table

    def camera_pose(self) -> tuple[float, float, float]:
        e = self.world._st.ego
        fwd = self.world.limits.length_m / 2 - 0.2
        return (e.x_m + fwd * math.cos(e.yaw_rad), e.y_m + fwd * math.sin(e.yaw_rad), e.yaw_rad)

    def scene(self) -> SceneState:
        """What the camera image of this tick depends on, copied (so it can be kept)."""
        w = self.world
        x, y, yaw, _, _ = w._poses() if w.n else (np.empty(0),) * 5
        return SceneState(w.tick, w.time_s, self.camera_pose(), (x.copy(), y.copy(), yaw.copy()))

    def _camera(self, w: int, h: int, scene: SceneState | None) -> tuple[np.ndarray, Any]:
        """The ground and sky in an array, and the PIL image the agents were drawn on (None:
        none in view, the array is the image)."""
        scene = scene or self.scene()
        f, cx, cy, v0, gx, gy, sky_img, fwd, left, up = self._ray_table(w, h)
        camx, camy, yaw = scene.camera
        c, s = math.cos(yaw), math.sin(yaw)
        k = 1.0 / TEX_RES_M
        col = gx * np.float32(c * k) - gy * np.float32(s * k) + np.float32((camx - self.x0) * k)
        row = gx * np.float32(-s * k) - gy * np.float32(c * k) + np.float32((self.y1 - camy) * k)
        ci = col.astype(np.int32)
        ri = row.astype(np.int32)
        np.clip(ci, 0, self.tw - 1, out=ci)
        np.clip(ri, 0, self.th - 1, out=ri)
        ri *= self.tw
        ri += ci
        out = np.empty((h, w, 3), dtype=np.uint8)
        out[:v0] = sky_img
        np.take(self.tex_flat, ri, axis=0, out=out[v0:].reshape(-1, 3))
        drawn = self._draw_agents(out, scene.agents, f, cx, cy, camx, camy, yaw, fwd, left, up)
        return out, drawn

    def camera(self, w: int = 320, h: int = 240, scene: SceneState | None = None) -> np.ndarray:
        """The camera image of ``scene`` (default: the world now); a pure function of it."""
        out, drawn = self._camera(w, h, scene)
        if drawn is not None:
            out[...] = np.asarray(drawn)
        return out

    def camera_jpeg(
        self, w: int = 320, h: int = 240, quality: int = 80, scene: SceneState | None = None
    ) -> bytes:
        """``jpeg(camera(w, h, scene), quality)``, the same bytes, without copying the drawn
        image back into an array and out again."""
        out, drawn = self._camera(w, h, scene)
        return encode_jpeg(drawn if drawn is not None else out, quality)

    def _part_table(self):
        """Static per-part arrays (agent index, dx, z0, L, W, H, colour) built once."""
        if getattr(self, "_parts", None) is None:
            world = self.world
            rows, cols = [], []
            for k in range(world.n):
                cls = world.cls[k]
                colour = PALETTES[cls][int(world.colour[k]) % len(PALETTES[cls])]
                for dx, z0, L, W, H, col in parts(
                    cls, world.length[k], world.width[k], world.height[k], colour
                ):
                    rows.append((k, dx, z0, L, W, H))
                    cols.append(col)
            arr = np.array(rows, dtype=float).reshape(-1, 6)
            self._parts = (arr[:, 0].astype(int), arr[:, 1:], np.array(cols).reshape(-1, 3))
        return self._parts

    def _draw_agents(self, img, agents, f, cx, cy, camx, camy, yaw, fwd, left, up) -> Any:
        """Agents (class parts) and scenery blocks as shaded 3D boxes, far to near, drawn on
        a PIL copy of ``img`` that is returned (None: nothing in view, ``img`` is the image)."""
        world = self.world
        c, s = math.cos(yaw), math.sin(yaw)
        blocks = []  # (bx, by, byaw, L, W, H, z0, colour, radius) per source
        if world.n:
            x, y, ayaw = agents
            pa, geo, pcol = self._part_table()
            dx, z0, L, W, H = geo.T
            pyaw = ayaw[pa]
            blocks.append(
                (
                    x[pa] + dx * np.cos(pyaw),
                    y[pa] + dx * np.sin(pyaw),
                    pyaw,
                    L,
                    W,
                    H,
                    z0,
                    pcol,
                    np.full(len(pa), 3.0),
                )
            )
        if len(self.buildings):
            b = self.buildings
            blocks.append(
                (
                    b[:, 0],
                    b[:, 1],
                    b[:, 2],
                    b[:, 3],
                    b[:, 4],
                    b[:, 5],
                    np.zeros(len(b)),
                    self.building_cols,
                    np.hypot(b[:, 3], b[:, 4]) / 2,
                )
            )
        if not blocks:
            return None
        bx, by, pyaw, L, W, H, z0, pcol, rad = (
            np.concatenate(v) for v in zip(*blocks, strict=True)
        )
        rx, ry = bx - camx, by - camy
        keep = ((rx * c + ry * s) > -rad - 3.0) & (np.hypot(rx, ry) - rad < self.max_range_m)
        if not keep.any():
            return None
        bx, by, pyaw, L, W, H, z0, pcol = (v[keep] for v in (bx, by, pyaw, L, W, H, z0, pcol))
        ca, sa = np.cos(pyaw), np.sin(pyaw)
        # 8 corners per part: bottom ring then top ring (front-left, back-left, back-right,
        # front-right)
        lx = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=float)[None, :] * (L / 2)[:, None]
        ly = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=float)[None, :] * (W / 2)[:, None]
        lz = np.where(np.arange(8) < 4, 0.0, 1.0)[None, :] * H[:, None] + z0[:, None]
        wx = bx[:, None] + lx * ca[:, None] - ly * sa[:, None] - camx
        wy = by[:, None] + lx * sa[:, None] + ly * ca[:, None] - camy
        wz = lz - self.cam_height_m
        vf = wx * c + wy * s
        vl = -wx * s + wy * c
        zc = vf * fwd[0] + wz * fwd[2]
        xc = -vl
        # cull parts entirely behind the near plane or entirely left/right of the view frustum
        half = (cx + 1.0) / f  # tan of the half horizontal field of view
        ok = zc.max(axis=1) >= NEAR_M
        in_front = zc.min(axis=1) > 0
        ok &= ~(in_front & ((xc > zc * half).all(axis=1) | (xc < -zc * half).all(axis=1)))
        if not ok.any():
            return None
        wx, wy, wz, xc, zc, vf = wx[ok], wy[ok], wz[ok], xc[ok], zc[ok], vf[ok]
        pcol, ca, sa = pcol[ok], ca[ok], sa[ok]
        yc = -(vf * up[0] + wz * up[2])
        straddle = zc.min(axis=1) < NEAR_M
        zs = np.maximum(zc, NEAR_M)
        u = cx + f * xc / zs
        v = cy + f * yc / zs
        faces = FACES
        shade = np.array([0.85, 0.85, 0.7, 0.7, 1.0])
        fx = wx[:, faces].mean(axis=2)  # (P, 5) face centres relative to the camera
        fy = wy[:, faces].mean(axis=2)
        fz = wz[:, faces].mean(axis=2)
        nx = np.stack([ca, -ca, -sa, sa, np.zeros_like(ca)], axis=1)
        ny = np.stack([sa, -sa, ca, -ca, np.zeros_like(ca)], axis=1)
        nz = np.zeros_like(nx)
        nz[:, 4] = 1.0
        visible = (nx * fx + ny * fy + nz * fz) < 0
        dist = np.sqrt(wx.mean(axis=1) ** 2 + wy.mean(axis=1) ** 2)
        order = np.argsort(-dist, kind="stable")
        # visible faces, far to near (row-major nonzero keeps the part order)
        pi, ki = np.nonzero(visible[order])
        parts_idx = order[pi]
        corner_idx = faces[ki]  # (F, 4)
        uv = np.stack(
            [u[parts_idx[:, None], corner_idx], v[parts_idx[:, None], corner_idx]], axis=-1
        ).tolist()
        cols = np.minimum(pcol[parts_idx] * shade[ki][:, None], 255).astype(int).tolist()
        cut = straddle[parts_idx].tolist()
        pil = Image.fromarray(img)
        dr = ImageDraw.Draw(pil)
        for n in range(len(cut)):
            if cut[n]:
                p = parts_idx[n]
                cam = np.stack([xc[p], yc[p], zc[p]], axis=-1)[corner_idx[n]]
                pts = clip_near(cam, f, cx, cy)
                if len(pts) >= 3:
                    dr.polygon(pts, fill=tuple(cols[n]))
            else:
                dr.polygon([tuple(q) for q in uv[n]], fill=tuple(cols[n]))
        return pil

    @staticmethod
    def jpeg(img: np.ndarray, quality: int = 80) -> bytes:
        return encode_jpeg(img, quality)

    # --- bird's-eye ---------------------------------------------------------------------------
    def bev(
        self, px_per_m: float = 6.0, around_ego_m: float | None = None, show_route: bool = True
    ) -> np.ndarray:
        world = self.world
        tex = Image.fromarray(self.texture)
        if around_ego_m is not None:
            e = world._st.ego
            c0, r0 = self._tex(e.x_m - around_ego_m, e.y_m + around_ego_m)
            c1, r1 = self._tex(e.x_m + around_ego_m, e.y_m - around_ego_m)
            box = (int(c0), int(r0), int(c1), int(r1))
            ox, oy = e.x_m - around_ego_m, e.y_m + around_ego_m
        else:
            xy = world.road.ref_xy
            pad = 15.0
            c0, r0 = self._tex(xy[:, 0].min() - pad, xy[:, 1].max() + pad)
            c1, r1 = self._tex(xy[:, 0].max() + pad, xy[:, 1].min() - pad)
            box = (int(c0), int(r0), int(c1), int(r1))
            ox, oy = xy[:, 0].min() - pad, xy[:, 1].max() + pad
        crop = tex.crop(box)
        scale = px_per_m * TEX_RES_M
        size = (max(1, int(crop.width * scale)), max(1, int(crop.height * scale)))
        pil = crop.resize(size, Image.Resampling.BILINEAR)
        dr = ImageDraw.Draw(pil)

        def px(x: float, y: float) -> tuple[float, float]:
            return ((x - ox) * px_per_m, (oy - y) * px_per_m)

        if show_route:
            pts = [px(p.x_m, p.y_m) for p in world._route.points]
            dr.line(pts, fill=(60, 200, 255), width=max(1, int(px_per_m * 0.15)))
        from services.world.geometry import box_corners

        if world.n:
            x, y, yaw, _, _ = world._poses()
            corners = box_corners(x, y, yaw, world.length, world.width)
            for k in range(world.n):
                cls = world.cls[k]
                col = PALETTES[cls][int(world.colour[k]) % len(PALETTES[cls])]
                dr.polygon([px(a, b) for a, b in corners[k]], fill=col, outline=(0, 0, 0))
        e = world._st.ego
        ec = box_corners(e.x_m, e.y_m, e.yaw_rad, world.limits.length_m, world.limits.width_m)
        dr.polygon([px(a, b) for a, b in ec], fill=EGO_COLOUR, outline=(255, 255, 255))
        return np.asarray(pil, dtype=np.uint8).copy()
