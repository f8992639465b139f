"""Compiled kernels of the dashcam (numba, cached on disk; the DVS emulator's kernels run on it
too): box geometry, selection, projection and shading, world illuminance at points, and the
last pass over the lit ground.

Per frame the boxes in view are a few dozen: numpy's per-call overhead, not arithmetic,
dominated their projection and shading. The arithmetic is that of the numpy code it replaced
(float64, no fastmath), face by face in the same order.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Corner indices of a box's faces (corners 0–3 bottom, 4–7 top, counter-clockwise from above):
# front (+x local), left (+y), back, right, top.
FACE_INDEX = np.array([(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7)])
# Per-face record of box_geometry: centre (3), unit normal (3), normal·centre, static radiance, albedo.
FACE_FIELDS = 9
_CORNER_X = np.array([1.0, 1.0, -1.0, -1.0])
_CORNER_Y = np.array([-1.0, 1.0, 1.0, -1.0])


@njit(cache=True)
def box_geometry(centre, heading, size, base, albedo, emission, light, sun_dir):
    """Corners (N, 8, 3) and face records (N, 5, FACE_FIELDS) of boxes standing at height
    `base`, of (length, width, height) `size`, turned by `heading`; the static radiance is
    albedo × light × (0.35 + 0.65·max(0, normal·sun)) + emission."""
    n = centre.shape[0]
    corners = np.empty((n, 8, 3))
    faces = np.empty((n, 5, FACE_FIELDS))
    normal = np.zeros((5, 3))
    half = np.empty(5)
    for b in range(n):
        c, s = math.cos(heading[b]), math.sin(heading[b])
        hl, hw, h = size[b, 0] / 2, size[b, 1] / 2, size[b, 2]
        for k in range(4):
            lx, ly = hl * _CORNER_X[k], hw * _CORNER_Y[k]
            x = centre[b, 0] + lx * c - ly * s
            y = centre[b, 1] + lx * s + ly * c
            corners[b, k, 0] = x
            corners[b, k, 1] = y
            corners[b, k, 2] = base[b]
            corners[b, k + 4, 0] = x
            corners[b, k + 4, 1] = y
            corners[b, k + 4, 2] = base[b] + h
        normal[0, 0], normal[0, 1] = c, s
        normal[1, 0], normal[1, 1] = -s, c
        normal[2, 0], normal[2, 1] = -c, -s
        normal[3, 0], normal[3, 1] = s, -c
        normal[4, 2] = 1.0
        half[0], half[1], half[2], half[3], half[4] = hl, hw, hl, hw, h / 2
        mid_z = base[b] + h / 2
        for f in range(5):
            cx = centre[b, 0] + normal[f, 0] * half[f]
            cy = centre[b, 1] + normal[f, 1] * half[f]
            cz = mid_z + normal[f, 2] * half[f]
            faces[b, f, 0], faces[b, f, 1], faces[b, f, 2] = cx, cy, cz
            faces[b, f, 3], faces[b, f, 4], faces[b, f, 5] = normal[f, 0], normal[f, 1], normal[f, 2]
            faces[b, f, 6] = normal[f, 0] * cx + normal[f, 1] * cy + normal[f, 2] * cz
            sun = normal[f, 0] * sun_dir[0] + normal[f, 1] * sun_dir[1] + normal[f, 2] * sun_dir[2]
            faces[b, f, 7] = albedo[b] * light[b] * (0.35 + 0.65 * max(0.0, sun)) + emission[b]
            faces[b, f, 8] = albedo[b]
    return corners, faces


@njit(cache=True)
def in_view(centre, radius, cam_xy, heading, half_fov, far_m):
    """Whether a box's bounding circle (centre, radius) may reach into the field of view,
    nearer than far_m (forward distance from the camera)."""
    dx, dy = centre[0] - cam_xy[0], centre[1] - cam_xy[1]
    c, s = math.cos(heading), math.sin(heading)
    f, r = dx * c + dy * s, -dx * s + dy * c
    return f + radius > 1.0 and f - radius < far_m and abs(r) < f * half_fov + radius + 2


@njit(cache=True)
def select_boxes(centre, radius, cam_xy, heading, half_fov, far_m):
    """Indices of the boxes in_view."""
    out = np.empty(centre.shape[0], np.int64)
    n = 0
    for b in range(centre.shape[0]):
        if in_view(centre[b], radius[b], cam_xy, heading, half_fov, far_m):
            out[n] = b
            n += 1
    return out[:n]


@njit(cache=True)
def box_faces(corners, faces, emitter, boxes, centre, radius, select, m, cam3, heading, half_fov, select_far_m, near,
              width, height, headlight, visibility_m, fade_far_m, horizon_sky, airlight, emitter_radiance):
    """Faces of boxes[i] (those in_view when `select`) that are wholly in front of the near
    plane, face the camera and may touch the image, box by box. m: 3×3 with
    m·(X − cam3) = (u·z, v·z, z). Returns depth (F,), fixed-point polygons (F, 4, 2)
    (4 fractional bits) and radiance (F,): static radiance + albedo·headlight/max(d, 2)²,
    faded into the horizon sky towards fade_far_m and through the air; emitters (rear lamps)
    radiate emitter_radiance as they are."""
    n = boxes.shape[0]
    depth = np.empty(5 * n)
    value = np.empty(5 * n)
    pts = np.empty((5 * n, 4, 2), np.int32)
    proj = np.empty((8, 3))
    uv = np.empty((8, 2), np.int32)
    count = 0
    lo_x, hi_x, lo_y, hi_y = -16, 16 * width, -16, 16 * height
    for i in range(n):
        b = boxes[i]
        if select and not in_view(centre[b], radius[b], cam3, heading, half_fov, select_far_m):
            continue
        z_min = np.inf
        for k in range(8):
            dx, dy, dz = corners[b, k, 0] - cam3[0], corners[b, k, 1] - cam3[1], corners[b, k, 2] - cam3[2]
            for r in range(3):
                proj[k, r] = m[r, 0] * dx + m[r, 1] * dy + m[r, 2] * dz
            z_min = min(z_min, proj[k, 2])
        if z_min <= near:
            continue
        for k in range(8):
            uv[k, 0] = np.int32(np.rint(proj[k, 0] / proj[k, 2] * 16.0))
            uv[k, 1] = np.int32(np.rint(proj[k, 1] / proj[k, 2] * 16.0))
        for f in range(5):
            rec = faces[b, f]
            if rec[3] * cam3[0] + rec[4] * cam3[1] + rec[5] * cam3[2] <= rec[6]:
                continue  # seen from behind
            x_min, x_max, y_min, y_max = hi_x + 1, lo_x - 1, hi_y + 1, lo_y - 1
            for j in range(4):
                k = FACE_INDEX[f, j]
                x_min, x_max = min(x_min, uv[k, 0]), max(x_max, uv[k, 0])
                y_min, y_max = min(y_min, uv[k, 1]), max(y_max, uv[k, 1])
            if x_max < lo_x or x_min > hi_x or y_max < lo_y or y_min > hi_y:
                continue  # wholly beyond an image edge: it would draw nothing
            d = math.sqrt((cam3[0] - rec[0]) ** 2 + (cam3[1] - rec[1]) ** 2 + (cam3[2] - rec[2]) ** 2)
            if emitter[b]:
                val = emitter_radiance
            else:
                own = rec[7] + rec[8] * headlight / max(d, 2.0) ** 2
                t = math.exp(-3.912 * d / visibility_m)
                fade = min(max((fade_far_m - d) / (0.3 * fade_far_m), 0.0), 1.0)
                val = (own * fade + horizon_sky * (1 - fade)) * t + airlight * (1 - t)
            for j in range(4):
                k = FACE_INDEX[f, j]
                pts[count, j, 0], pts[count, j, 1] = uv[k, 0], uv[k, 1]
            depth[count], value[count] = d, val
            count += 1
    return depth[:count], pts[:count], value[:count]


@njit(cache=True)
def illuminance(points, ambient, tunnel_light, polygons, polygon_starts, lamps, reach_m, lamp_height_m, lamp_intensity):
    """World illuminance at points (M, 2) (see illumination.WorldIllumination): ambient, or
    tunnel_light inside one of the polygons (vertices polygons[polygon_starts[i]:
    polygon_starts[i + 1]], even-odd rule), plus I·h³/d³/h² of each lamp within reach_m per axis."""
    out = np.empty(points.shape[0])
    h2 = lamp_height_m * lamp_height_m
    for i in range(points.shape[0]):
        x, y = points[i, 0], points[i, 1]
        e = ambient
        for t in range(polygon_starts.shape[0] - 1):
            a, b = polygon_starts[t], polygon_starts[t + 1]
            inside = False
            for j in range(a, b):
                k = j + 1 if j + 1 < b else a
                y0, y1 = polygons[j, 1], polygons[k, 1]
                if (y0 > y) != (y1 > y):
                    x0, x1 = polygons[j, 0], polygons[k, 0]
                    if x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
                        inside = not inside
            if inside:
                e = tunnel_light
        for j in range(lamps.shape[0]):
            dx, dy = x - lamps[j, 0], y - lamps[j, 1]
            if abs(dx) <= reach_m and abs(dy) <= reach_m:
                e += lamp_intensity * lamp_height_m**3 / (dx * dx + dy * dy + h2) ** 1.5 / h2
        out[i] = e
    return out


@njit(cache=True)
def vehicle_geometry(centre, heading, size, albedo, light, sun_dir, rear_lamps):
    """box_geometry of vehicles standing on the ground, then (rear_lamps) two emissive boxes
    0.05 × 0.35 × 0.2 m per vehicle, 0.8 m up, 0.7 m either side of its axis, 5 cm behind its
    rear face. Returns corners, face records and the emitter flag per box."""
    n = centre.shape[0]
    m = 2 * n if rear_lamps else 0
    zeros = np.zeros(n)
    corners, faces = box_geometry(centre, heading, size, zeros, albedo, zeros, light, sun_dir)
    if m == 0:
        return corners, faces, np.zeros(n, np.bool_)
    lamp_centre = np.empty((m, 2))
    lamp_heading = np.empty(m)
    lamp_size = np.empty((m, 3))
    for i in range(n):
        c, s = math.cos(heading[i]), math.sin(heading[i])
        back = size[i, 0] / 2 + 0.05
        bx, by = centre[i, 0] - back * c, centre[i, 1] - back * s
        for j, side in enumerate((-0.7, 0.7)):
            lamp_centre[2 * i + j, 0] = bx + side * -s
            lamp_centre[2 * i + j, 1] = by + side * c
            lamp_heading[2 * i + j] = heading[i]
            lamp_size[2 * i + j, 0], lamp_size[2 * i + j, 1], lamp_size[2 * i + j, 2] = 0.05, 0.35, 0.2
    lamp_zeros = np.zeros(m)
    lamp_corners, lamp_faces = box_geometry(lamp_centre, lamp_heading, lamp_size, np.full(m, 0.8), lamp_zeros, lamp_zeros,
                                            lamp_zeros, sun_dir)
    emitter = np.zeros(n + m, np.bool_)
    emitter[n:] = True
    return np.concatenate((corners, lamp_corners)), np.concatenate((faces, lamp_faces)), emitter


@njit(cache=True)
def combine_lit_ground(out, albedo, light, weight, head_weight, air, far_weight, far, box_row0, box_col0):
    """Ground radiance where a world light map lights it: out = air + far·far_weight (its
    rows) + albedo·(light·weight + head_weight) over the box of the light map's samples."""
    rows, cols = out.shape
    far_rows = far_weight.shape[0]
    for r in range(rows):
        if r < far_rows:
            for c in range(cols):
                out[r, c] = air[r, c] + far_weight[r, c] * far
        else:
            for c in range(cols):
                out[r, c] = air[r, c]
    for rr in range(light.shape[0]):
        r = rr + box_row0
        for cc in range(light.shape[1]):
            c = cc + box_col0
            out[r, c] += albedo[r, c] * (light[rr, cc] * weight[rr, cc] + head_weight[rr, cc])
