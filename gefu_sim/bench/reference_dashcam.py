"""The dashcam renderer as it was before issue 12's rewrite, frozen for benchmarks and tests.

A verbatim copy of gefu_sim/render/dashcam.py and the GroundMap of gefu_sim/render/ground.py
at commit f38af66 (per-row numpy sampling maps, light map and pyramid redrawn every 20 m,
boxes faced one by one): `gefu-sim bench env` times it beside the current renderer in the same
run, and tests/test_render_equivalence.py can regenerate its reference images from it. Not used
by the environment; do not edit (fix the current renderer instead).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from highway_env.road.lane import LineType

from gefu_sim.render.camera import CameraConfig, PinholeCamera, car_frame
from gefu_sim.render.lighting import LightingConfig
from gefu_sim.render.road_geometry import SampledLane
from gefu_sim.render.world import Boxes, WorldContent

STRIPE_SPACING_M, STRIPE_LENGTH_M = 4.33, 3.0
MARKING_ALBEDO = 0.6


def albedo_code(albedo: np.ndarray | float) -> np.ndarray:
    return np.clip(np.rint(255.0 * np.sqrt(np.clip(albedo, 0, 1))), 0, 255).astype(np.uint8)


def reference_renderer(current) -> ReferenceDashcamRenderer:
    """The frozen renderer for the same camera, lighting, lanes, textures and world as
    `current` (a gefu_sim.render.dashcam.DashcamRenderer)."""
    ground = ReferenceGroundMap(current.ground.lanes, current.ground.textures)
    return ReferenceDashcamRenderer(current.config, current.lighting, ground, current.world)


HEADLIGHT_FORWARD_M = 2.0  # lamps at the front bumper, from the vehicle centre
HEADLIGHT_HEIGHT_M = 0.7
LIGHT_RES_M = 0.5
VEHICLE_HEIGHT_M = 1.5
_FACE_INDEX = np.array([(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7)])  # 4 sides, top


class ReferenceDashcamRenderer:
    def __init__(self, camera: CameraConfig, lighting: LightingConfig, ground: ReferenceGroundMap, world: WorldContent) -> None:
        self.config = camera
        self.lighting = lighting
        self.cam = PinholeCamera(camera)
        self.ground = ground
        self.world = world
        w, h = camera.width, camera.height
        self.first_ground_row = max(0, int(math.floor(self.cam.horizon_row)) + 1)
        rows = np.arange(self.first_ground_row, h, dtype=np.float64)
        self._bands = self._make_bands(rows)
        fwd, right, dist = self.cam.pixel_rays(rows[:, None], np.arange(w)[None, :])
        self._fwd, self._right = fwd.astype(np.float32), right.astype(np.float32)
        self._ground_weight, self._far_term = self._atmosphere(dist)
        self._head = self._headlight_ground(fwd, right) if lighting.headlights else None
        self._sky = self._sky_image()
        self._glare = self._glare_kernel() if lighting.sun_intensity > 0 else None
        self._light_map = None
        self._light_stamp = -1
        self._sun_dir = self._sun_direction()
        self._object_distance_m = 1.5 * camera.draw_distance_m  # boxes are cheap: see them further

    # ---------------------------------------------------------------- precomputation
    def _make_bands(self, rows: np.ndarray):
        """Row bands sharing a mip level and a depth-supersampling count."""
        res = self.ground.res_m
        centre = np.full_like(rows, self.cam.cx)
        fwd, _, dist = self.cam.pixel_rays(rows, centre)
        fwd_next, _, _ = self.cam.pixel_rays(rows - 1.0, centre)
        depth_fp = np.nan_to_num(np.abs(fwd_next - fwd), nan=1e3, posinf=1e3)
        lateral_fp = dist / self.cam.focal_px
        # Anisotropic filtering: the mip level follows the lateral footprint (so lane markings
        # keep their width), up to 8 sub-rows cover the longer footprint along the depth; only
        # where that is not enough does the level rise further.
        footprint = np.maximum(lateral_fp, depth_fp / 8)
        level = np.clip(np.floor(np.log2(np.maximum(footprint / res, 1.0))), 0, 8).astype(int)
        n_sub = (2 ** np.clip(np.ceil(np.log2(np.maximum(depth_fp / (res * 2.0**level), 1.0))), 0, 3)).astype(int)
        # Near the horizon every row has its own level; rows whose footprint needs level >= 3
        # share one band at the coarsest level among them (each band costs a remap call).
        level = np.where(level >= 3, level.max(), level)
        n_sub = np.where(level >= 3, n_sub.max(), n_sub)
        bands, start = [], 0
        for i in range(1, len(rows) + 1):
            if i == len(rows) or (level[i], n_sub[i]) != (level[start], n_sub[start]):
                r = rows[start:i]
                k = int(n_sub[start])
                sub = (r[None, :] + (np.arange(k)[:, None] + 0.5) / k - 0.5).reshape(-1)
                f, rt, _ = self.cam.pixel_rays(sub[:, None], np.arange(self.config.width)[None, :])
                bands.append((start, i, int(level[start]), k, f.astype(np.float32), rt.astype(np.float32)))
                start = i
        return bands

    def _atmosphere(self, dist: np.ndarray):
        """Per ground pixel: weight of its own radiance, and the additive far/fog term factor."""
        lt = self.lighting
        d = np.nan_to_num(dist, nan=1e6)
        fade_start = 0.8 * self.config.draw_distance_m
        fade = np.clip((self.config.draw_distance_m - d) / (self.config.draw_distance_m - fade_start), 0, 1)
        transmit = np.exp(-3.912 * d / lt.visibility_m)
        # radiance = (own·fade + far·(1−fade))·T + air·(1−T), far = mean asphalt/verge albedo × ambient
        return (fade * transmit).astype(np.float32), ((1 - fade) * transmit, 1 - transmit)

    def _headlight_ground(self, fwd: np.ndarray, right: np.ndarray) -> np.ndarray:
        lt = self.lighting
        dx = fwd - (HEADLIGHT_FORWARD_M - self.config.forward_m)
        d2 = dx**2 + right**2 + HEADLIGHT_HEIGHT_M**2
        d = np.sqrt(d2)
        az = np.arctan2(right, dx)
        depression = np.degrees(np.arctan2(HEADLIGHT_HEIGHT_M, np.sqrt(dx**2 + right**2)))
        # Low beam: aimed ~1.5° down (10–40 m ahead), cut off above 0.3° below horizontal.
        vertical = np.where(depression < 1.5, np.clip((depression - 0.3) / 1.2, 0, 1),
                            np.exp(-(((depression - 1.5) / 2.5) ** 2)))
        lobe = np.exp(-((np.degrees(az) / lt.headlight_spread_deg) ** 2)) * vertical
        e = lt.headlight_intensity * lobe * (HEADLIGHT_HEIGHT_M / d) / d2
        return np.nan_to_num(np.where(dx > 0, e, 0.0)).astype(np.float32)

    def _sky_image(self) -> np.ndarray:
        lt = self.lighting
        h, w = self.config.height, self.config.width
        rows = np.arange(h, dtype=np.float64)
        elev = np.arctan2(self.cam.horizon_row - rows, self.cam.focal_px)  # elevation of each row
        t = np.clip(elev / (math.pi / 4), 0, 1)
        sky = lt.sky * (1 + (lt.sky_zenith_ratio - 1) * t)
        if lt.fog_visibility_m:
            sky = np.full_like(sky, lt.airlight)
        return np.repeat(sky[:, None], w, axis=1).astype(np.float32)

    def _glare_kernel(self) -> np.ndarray:
        lt = self.lighting
        h, w = self.config.height, self.config.width
        y, x = np.mgrid[-h : h + 1, -w : w + 1].astype(np.float32)
        rho2 = x**2 + y**2
        halo = 0.02 * lt.sun_intensity / (1 + rho2 / lt.glare_radius_px**2) ** 1.5
        disc = lt.sun_intensity * (rho2 <= 9)
        return (halo + disc).astype(np.float32)

    def _sun_direction(self) -> np.ndarray:
        lt = self.lighting
        if lt.sun_intensity > 0:
            az, el = math.radians(lt.sun_azimuth_deg), math.radians(lt.sun_elevation_deg)
        else:
            az, el = math.radians(40.0), math.radians(50.0)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])

    # ---------------------------------------------------------------- per frame
    def render(self, position: np.ndarray, heading: float, vehicles: list = (), tunnel_inside: bool = False) -> np.ndarray:
        """Irradiance image for the car at `position` (world m) with `heading` (rad)."""
        cfg = self.config
        cam_xy = np.asarray(position, dtype=np.float64) + cfg.forward_m * np.array([math.cos(heading), math.sin(heading)])
        self.ground.ensure(cam_xy)
        image = self._sky.copy()
        g0 = self.first_ground_row
        image[g0:] = self._ground(cam_xy, heading)
        faces = self._box_faces(self.world.objects, cam_xy, heading)
        faces += self._vehicle_faces(vehicles, cam_xy, heading)
        faces += self._tunnel_faces(cam_xy, heading)
        for _, poly, value in sorted(faces, key=lambda f: -f[0]):
            cv2.fillConvexPoly(image, poly, float(value), lineType=cv2.LINE_8, shift=4)
        if self._glare is not None:
            self._add_glare(image, heading, tunnel_inside)
        return image

    def _ground(self, cam_xy: np.ndarray, heading: float) -> np.ndarray:
        g = self.ground
        c, s = math.cos(heading), math.sin(heading)
        inv = 1.0 / g.res_m
        ox, oy = (cam_xy[0] - g.origin[0]) * inv, (cam_xy[1] - g.origin[1]) * inv
        a, b = np.float32(c * inv), np.float32(s * inv)
        albedo = np.empty(self._fwd.shape, np.float32)
        for r0, r1, level, k, fwd, right in self._bands:
            mx = fwd * a - right * b + np.float32(ox)
            my = fwd * b + right * a + np.float32(oy)
            sample = g.sample(mx, my, level)
            albedo[r0:r1] = sample.reshape(k, r1 - r0, -1).mean(axis=0) if k > 1 else sample
        light = self._ground_light(cam_xy, a, b, ox, oy)
        radiance = albedo * light
        weight, (far_w, air_w) = self._ground_weight, self._far_term
        far = 0.11 * self._light_at(cam_xy)
        return radiance * weight + (far * far_w + self.lighting.airlight * air_w).astype(np.float32)

    def _ground_light(self, cam_xy, a, b, ox, oy):
        lt = self.lighting
        if len(self.world.lamps) == 0 and not self.world.tunnels:
            light = np.float32(lt.ambient)
        else:
            self._ensure_light_map()
            scale = np.float32(self.ground.res_m / LIGHT_RES_M)
            mx = (self._fwd * a - self._right * b + np.float32(ox) + 0.5) * scale - 0.5
            my = (self._fwd * b + self._right * a + np.float32(oy) + 0.5) * scale - 0.5
            light = cv2.remap(self._light_map, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self._head is not None:
            light = light + self._head
        return light

    def _ensure_light_map(self) -> None:
        """World illuminance on the ground (ambient, lamp pools, tunnels) at LIGHT_RES_M."""
        g = self.ground
        if self._light_stamp == g.redraws:
            return
        lt = self.lighting
        n = int(round(g.size_px * g.res_m / LIGHT_RES_M))
        ys, xs = np.mgrid[0:n, 0:n].astype(np.float64) * LIGHT_RES_M
        xs += g.origin[0]
        ys += g.origin[1]
        e = np.full((n, n), lt.ambient, np.float64)
        for t in self.world.tunnels:
            left = t.centre + t.half_width_m * np.stack([np.sin(t.heading), -np.cos(t.heading)], 1)
            right = t.centre - t.half_width_m * np.stack([np.sin(t.heading), -np.cos(t.heading)], 1)
            poly = np.rint((np.concatenate([left, right[::-1]]) - g.origin) / LIGHT_RES_M * 16).astype(np.int32)
            mask = np.zeros((n, n), np.uint8)
            cv2.fillPoly(mask, [poly], 1, shift=4)
            e[mask > 0] = lt.tunnel_light
        extent = n * LIGHT_RES_M
        near = self.world.lamps[np.all((self.world.lamps > g.origin - 40) & (self.world.lamps < g.origin + extent + 40), 1)]
        h = lt.street_light_height_m
        for lx, ly in near:
            sl = (slice(max(0, int((ly - g.origin[1] - 40) / LIGHT_RES_M)), int((ly - g.origin[1] + 40) / LIGHT_RES_M) + 1),
                  slice(max(0, int((lx - g.origin[0] - 40) / LIGHT_RES_M)), int((lx - g.origin[0] + 40) / LIGHT_RES_M) + 1))
            d2 = (xs[sl] - lx) ** 2 + (ys[sl] - ly) ** 2 + h * h
            e[sl] += lt.street_light_intensity * h**3 / d2**1.5 / (h * h)
        self._light_map = e.astype(np.float32)
        self._light_stamp = g.redraws

    def _light_at(self, xy: np.ndarray):
        """World illuminance (no headlights) at points (..., 2)."""
        if self._light_map is None:
            return np.full(np.shape(xy)[:-1], self.lighting.ambient) if np.ndim(xy) > 1 else self.lighting.ambient
        n = self._light_map.shape[0]
        ij = np.clip(((np.asarray(xy) - self.ground.origin) / LIGHT_RES_M).astype(int), 0, n - 1)
        return self._light_map[ij[..., 1], ij[..., 0]]

    # ---------------------------------------------------------------- boxes and quads
    def _project_faces(self, corners_xyz: np.ndarray, cam_xy, heading, shade_fn) -> list:
        """corners_xyz: (N, 8, 3) world corners (bottom 4 then top 4, counter-clockwise seen
        from above). Returns (depth, int polygon, radiance) per face that faces the camera,
        for boxes wholly in front of the near plane and overlapping the image.
        shade_fn(box_idx (M,), unit_normals (M, 3), depths (M,)) -> radiance (M,)."""
        if len(corners_xyz) == 0:
            return []
        f, r = car_frame(corners_xyz[..., :2], cam_xy, heading)
        x, y, z = self.cam.to_camera(f, r, corners_xyz[..., 2] - self.config.height_m)
        keep = np.flatnonzero(z.min(1) > PinholeCamera.NEAR_M)
        if keep.size == 0:
            return []
        u, v = self.cam.project((x[keep], y[keep], z[keep]))
        on_image = (u.max(1) >= 0) & (u.min(1) < self.config.width) & (v.max(1) >= 0) & (v.min(1) < self.config.height)
        keep, u, v = keep[on_image], u[on_image], v[on_image]
        if keep.size == 0:
            return []
        quads = corners_xyz[keep][:, _FACE_INDEX]  # (N, 5, 4, 3)
        centre = quads.mean(2)
        normal = np.cross(quads[:, :, 1] - quads[:, :, 0], quads[:, :, 3] - quads[:, :, 0])
        cam3 = np.array([cam_xy[0], cam_xy[1], self.config.height_m])
        to_cam = cam3 - centre
        box_i, face_i = np.nonzero(np.einsum("nfk,nfk->nf", normal, to_cam) > 0)
        if box_i.size == 0:
            return []
        depth = np.linalg.norm(to_cam[box_i, face_i], axis=1)
        unit = normal[box_i, face_i]
        unit = unit / (np.linalg.norm(unit, axis=1, keepdims=True) + 1e-12)
        values = shade_fn(keep[box_i], unit, depth)
        pts = np.rint(np.stack([u, v], -1) * 16).astype(np.int32)[:, _FACE_INDEX]  # (N, 5, 4, 2)
        return list(zip(depth.tolist(), pts[box_i, face_i], values.tolist()))

    def _select(self, centres: np.ndarray, cam_xy, heading, radius: np.ndarray) -> np.ndarray:
        f, r = car_frame(centres, cam_xy, heading)
        half = math.tan(math.radians(self.config.hfov_deg) / 2)
        return np.flatnonzero((f + radius > 1.0) & (f - radius < self._object_distance_m) & (np.abs(r) < f * half + radius + 2))

    def _face_radiance(self, albedo: np.ndarray, normal: np.ndarray, depth: np.ndarray, at_xy: np.ndarray,
                       emission: np.ndarray | float = 0.0) -> np.ndarray:
        """Radiance of box faces: albedo × (world light × sun/sky shading + headlights) +
        emission, through fog, fading into the horizon sky towards the object draw distance
        (so nothing pops into view)."""
        lt = self.lighting
        e = self._light_at(at_xy) * (0.35 + 0.65 * np.maximum(0.0, normal @ self._sun_dir))
        if self._head is not None:
            e = e + lt.headlight_intensity * 0.3 / np.maximum(depth, 2.0) ** 2
        t = np.exp(-3.912 * depth / lt.visibility_m)
        far = self._object_distance_m
        fade = np.clip((far - depth) / (0.3 * far), 0.0, 1.0)
        own = albedo * e + emission
        return (own * fade + self._sky[int(max(self.cam.horizon_row, 0)), 0] * (1 - fade)) * t + lt.airlight * (1 - t)

    def _box_faces(self, boxes: Boxes, cam_xy, heading) -> list:
        idx = self._select(boxes.centre, cam_xy, heading, boxes.size[:, :2].max(1))
        if idx.size == 0:
            return []
        corners = box_corners(boxes.centre[idx], boxes.heading[idx], boxes.size[idx], boxes.base[idx])
        return self._project_faces(
            corners, cam_xy, heading,
            lambda n, normal, depth: self._face_radiance(boxes.albedo[idx[n]], normal, depth, boxes.centre[idx[n]],
                                                         boxes.emission[idx[n]]),
        )

    def _vehicle_faces(self, vehicles, cam_xy, heading) -> list:
        if not vehicles:
            return []
        centre = np.array([v.position for v in vehicles])
        heads = np.array([v.heading for v in vehicles])
        size = np.array([[v.LENGTH, v.WIDTH, VEHICLE_HEIGHT_M] for v in vehicles])
        albedo = np.array([getattr(v, "albedo", 0.3) for v in vehicles])  # set by the env per episode
        boxes = Boxes.standing(centre, heads, size, albedo)
        faces = self._box_faces(boxes, cam_xy, heading)
        if self.lighting.headlights:  # rear lamps: emissive patches on the rear faces
            faces += self._rear_lamps(boxes, cam_xy, heading)
        return faces

    def _rear_lamps(self, boxes: Boxes, cam_xy, heading) -> list:
        idx = self._select(boxes.centre, cam_xy, heading, boxes.size[:, :2].max(1))
        out = []
        for i in idx:
            c, s = math.cos(boxes.heading[i]), math.sin(boxes.heading[i])
            back = boxes.centre[i] - (boxes.size[i, 0] / 2 + 0.05) * np.array([c, s])
            lamps = back + np.array([[-s, c]]) * np.array([[-0.7], [0.7]])
            size = np.tile([[0.05, 0.35, 0.2]], (2, 1))
            corners = box_corners(lamps, np.full(2, boxes.heading[i]), size, z0=0.8)
            out += self._project_faces(corners, cam_xy, heading, lambda n, normal, depth: np.full(len(n), 0.5))
        return out

    def _tunnel_faces(self, cam_xy, heading) -> list:
        out = []
        for t in self.world.tunnels:
            f, r = car_frame(t.centre, cam_xy, heading)
            sel = np.flatnonzero((f > -8) & (f < self.config.draw_distance_m))
            if sel.size == 0:
                continue
            lo, hi = max(sel.min() - 1, 0), min(sel.max() + 1, len(t.centre) - 1)
            to_left = np.stack([np.sin(t.heading), -np.cos(t.heading)], 1)  # −r direction
            left = t.centre + to_left * t.half_width_m
            right = t.centre - to_left * t.half_width_m
            quads = []
            for i in range(lo, hi):
                for wall in (left, right):
                    quads.append(np.array([[*wall[i], 0], [*wall[i + 1], 0], [*wall[i + 1], t.height_m], [*wall[i], t.height_m]]))
                quads.append(np.array([[*left[i], t.height_m], [*left[i + 1], t.height_m], [*right[i + 1], t.height_m],
                                       [*right[i], t.height_m]]))
            for end in (0, len(t.centre) - 1):  # portal walls around each opening
                if lo <= end <= hi:
                    quads += _portal(left[end], right[end], t.heading[end], t.height_m)
            out += self._tunnel_quads(quads, cam_xy, heading)
        return out

    def _tunnel_quads(self, quads: list, cam_xy, heading) -> list:
        """Concrete (albedo 0.4) lit by the tunnel lighting and the headlights; near-clipped."""
        out = []
        lt = self.lighting
        for quad in quads:
            f, r = car_frame(quad[:, :2], cam_xy, heading)
            x, y, z = self.cam.to_camera(f, r, quad[:, 2] - self.config.height_m)
            poly = _clip_near(np.stack([x, y, z], 1), PinholeCamera.NEAR_M)
            if len(poly) < 3:
                continue
            u, v = self.cam.project((poly[:, 0], poly[:, 1], poly[:, 2]))
            depth = float(np.mean(poly[:, 2]))
            e = lt.tunnel_light * 0.4
            if self._head is not None:
                e += lt.headlight_intensity * 0.3 / max(depth, 2.0) ** 2
            t = math.exp(-3.912 * depth / lt.visibility_m)
            value = 0.4 * e * t + lt.airlight * (1 - t)
            out.append((depth, np.rint(np.stack([u, v], 1) * 16).astype(np.int32), value))
        return out

    def _add_glare(self, image: np.ndarray, heading: float, covered: bool) -> None:
        if covered:
            return
        d = self._sun_dir
        c, s = math.cos(heading), math.sin(heading)
        f, r = d[0] * c + d[1] * s, -d[0] * s + d[1] * c
        x, y, z = self.cam.to_camera(np.array(f), np.array(r), np.array(d[2]))
        if z <= 0.05:
            return
        u, v = self.cam.project((x, y, z))
        h, w = image.shape
        iu, iv = int(round(float(u))), int(round(float(v)))
        if not (-w < iu < 2 * w and -h < iv < 2 * h):
            return
        # kernel centre is at (h, w); image pixel (row, col) ↔ kernel (row − iv + h, col − iu + w)
        r0, c0 = h - iv, w - iu
        kr0, kc0 = max(r0, 0), max(c0, 0)
        kr1, kc1 = min(r0 + h, 2 * h + 1), min(c0 + w, 2 * w + 1)
        if kr1 <= kr0 or kc1 <= kc0:
            return
        image[kr0 - r0 : kr1 - r0, kc0 - c0 : kc1 - c0] += self._glare[kr0:kr1, kc0:kc1]


def box_corners(centre: np.ndarray, heading: np.ndarray, size: np.ndarray, z0: np.ndarray | float = 0.0) -> np.ndarray:
    """(N, 8, 3) corners: bottom face (at height z0) then top face, same rotational order."""
    z0 = np.broadcast_to(np.asarray(z0, dtype=float), (len(centre),))[:, None, None]
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = size[:, 0] / 2, size[:, 1] / 2
    local = np.stack([np.stack([hl, -hw], 1), np.stack([hl, hw], 1), np.stack([-hl, hw], 1), np.stack([-hl, -hw], 1)], 1)
    xy = centre[:, None, :] + np.stack([local[..., 0] * c[:, None] - local[..., 1] * s[:, None],
                                         local[..., 0] * s[:, None] + local[..., 1] * c[:, None]], -1)
    ones = np.ones(xy.shape[:2] + (1,))
    bottom = np.concatenate([xy, z0 * ones], -1)
    top = np.concatenate([xy, (z0 + size[:, 2][:, None, None]) * ones], -1)
    return np.concatenate([bottom, top], 1)


def _portal(left: np.ndarray, right: np.ndarray, heading: float, height: float) -> list:
    """Wall faces framing a tunnel opening (left, right and above)."""
    side = (right - left) / (np.linalg.norm(right - left) + 1e-9)
    far_l, far_r = left - side * 25, right + side * 25
    top = height + 8
    return [
        np.array([[*far_l, 0], [*left, 0], [*left, top], [*far_l, top]]),
        np.array([[*right, 0], [*far_r, 0], [*far_r, top], [*right, top]]),
        np.array([[*left, height], [*right, height], [*right, top], [*left, top]]),
    ]


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a camera-space polygon (N, 3) against z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)


class ReferenceGroundMap:
    """World-aligned albedo map with a mip pyramid, redrawn around the car as it moves."""

    def __init__(
        self,
        lanes: list[SampledLane],
        textures: dict[str, np.ndarray],
        res_m: float = 0.1,
        half_size_m: float = 120.0,
        recentre_m: float = 20.0,
    ) -> None:
        self.lanes = lanes
        self.textures = textures
        self.res_m = res_m
        self.size_px = int(round(2 * half_size_m / res_m))
        self.half_size_m = half_size_m
        self.recentre_m = recentre_m
        self.origin = None  # world (x, y) of pixel (0, 0)'s centre
        self.centre = None
        self.pyramid: list[np.ndarray] = []
        self.redraws = 0

    def ensure(self, centre_xy: np.ndarray) -> None:
        if self.centre is None or np.max(np.abs(centre_xy - self.centre)) > self.recentre_m:
            self._draw(centre_xy)

    def to_pixels(self, world_x: np.ndarray, world_y: np.ndarray):
        inv = 1.0 / self.res_m
        return (world_x - self.origin[0]) * inv, (world_y - self.origin[1]) * inv

    def _draw(self, centre_xy: np.ndarray) -> None:
        res, n = self.res_m, self.size_px
        ij0 = np.floor((np.asarray(centre_xy) - self.half_size_m) / res).astype(np.int64)
        self.origin = ij0 * res
        self.centre = np.asarray(centre_xy, dtype=np.float64).copy()
        albedo = _tiled(self.textures["verge"], ij0, n)
        road = np.zeros((n, n), np.uint8)
        marks_solid, marks_dash = [], []
        for lane in self.lanes:
            for run in _runs_inside(lane.centre, self.origin, n * res, margin_m=10.0):
                left, right = self._px(lane.left[run]), self._px(lane.right[run])
                cv2.fillPoly(road, [np.concatenate([left, right[::-1]])], 255, lineType=cv2.LINE_8, shift=4)
                for side, edge in ((0, left), (1, right)):
                    kind = lane.line_types[side]
                    if kind in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                        marks_solid.append(edge)
                    elif kind == LineType.STRIPED:
                        marks_dash.extend(_dashes(edge, lane.s[run]))
        cv2.copyTo(_tiled(self.textures["asphalt"], ij0, n), road, albedo)
        thickness = max(1, int(round(0.15 / res)))
        code = int(albedo_code(MARKING_ALBEDO))
        if marks_solid:
            cv2.polylines(albedo, marks_solid, False, code, thickness, cv2.LINE_AA, shift=4)
        if marks_dash:
            cv2.polylines(albedo, marks_dash, False, code, thickness, cv2.LINE_AA, shift=4)
        # Linear albedo as float32 for sampling: remap costs the same as on uint8 and the
        # per-frame decoding disappears.
        linear = albedo.astype(np.float32)
        linear = cv2.multiply(linear, linear, scale=1.0 / 255.0**2)
        self.pyramid = [linear]
        while min(self.pyramid[-1].shape) > 64:
            self.pyramid.append(cv2.pyrDown(self.pyramid[-1]))
        self.redraws += 1

    def _px(self, xy: np.ndarray) -> np.ndarray:
        """World points → int32 pixel coordinates with 4 fractional bits (cv2 shift=4)."""
        return np.rint((xy - self.origin) / self.res_m * 16).astype(np.int32)

    def sample(self, mx: np.ndarray, my: np.ndarray, level: int) -> np.ndarray:
        """Bilinear albedo at level-0 pixel coordinates (float32 arrays) from mip `level`."""
        level = min(level, len(self.pyramid) - 1)
        scale = np.float32(0.5**level)
        img = self.pyramid[level]
        if level:
            mx = (mx + np.float32(0.5)) * scale - np.float32(0.5)
            my = (my + np.float32(0.5)) * scale - np.float32(0.5)
        return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _tiled(tile: np.ndarray, ij0: np.ndarray, n: int) -> np.ndarray:
    """An n×n window of the infinite periodic tiling whose pixel (0, 0) is world pixel ij0."""
    t = tile.shape[0]
    ox, oy = int(ij0[0] % t), int(ij0[1] % t)
    reps = n // t + 2
    big = np.tile(tile, (reps, reps))
    return np.ascontiguousarray(big[oy : oy + n, ox : ox + n])


def _runs_inside(points: np.ndarray, origin: np.ndarray, extent_m: float, margin_m: float) -> list[slice]:
    inside = np.all((points >= origin - margin_m) & (points <= origin + extent_m + margin_m), axis=1)
    if not inside.any():
        return []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
    return [slice(a, b) for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]


def _dashes(edge_px: np.ndarray, s_m: np.ndarray) -> list[np.ndarray]:
    on = (s_m % STRIPE_SPACING_M) < STRIPE_LENGTH_M
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    return [edge_px[a:b] for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]
