"""Procedural textures: building facades (windows, balconies, shop fronts, signs, wear) and the ground plan.

Textures are RGBA uint8 drawn with OpenCV primitives plus seeded noise, so every wall is deterministic
from (building seed, wall index) and rich in fine detail for local features.
"""

from __future__ import annotations

import cv2
import numpy as np
import shapely

from spotter.mapdata import MapData
from spotter.sim.styles import STYLES, FacadeParams


def _noise(rng: np.random.Generator, h: int, w: int, ppm: float, cell_m: float, amp: float) -> np.ndarray:
    """Smooth value noise: a coarse random grid (sized in metres, so every texture resolution draws the same
    grid) upsampled bicubically to h x w pixels (float32, zero mean)."""
    gh, gw = max(2, int(h / ppm / cell_m + 0.5) + 2), max(2, int(w / ppm / cell_m + 0.5) + 2)
    coarse = rng.standard_normal((gh, gw), dtype=np.float32) * np.float32(amp)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)


def _material(fac: FacadeParams, rng: np.random.Generator, h: int, w: int, ppm: float) -> np.ndarray:
    """Base wall colour with the style's surface pattern (stucco blotches, bricks, ashlar blocks, panels)."""
    base = np.asarray(fac.wall_rgb, np.float32)
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    material = STYLES[fac.style].material
    shade = _noise(rng, h, w, ppm, 1.5, 7.0) + _noise(rng, h, w, ppm, 0.25, 3.0)
    if material == "brick":
        bh, bw = 0.075 * ppm * 1.4, 0.25 * ppm * 1.2
        rows, cols = int(h / bh) + 2, int(w / bw) + 3
        tone = rng.standard_normal((rows, cols), dtype=np.float32) * 14.0
        yy = (np.arange(h) / bh).astype(int)
        xx = np.arange(w, dtype=np.float32)[None, :] / np.float32(bw) + np.float32(0.5) * (yy[:, None] % 2)
        shade = shade + tone[yy[:, None], xx.astype(int)]
        mortar = ((np.arange(h) % bh) < 1.0)[:, None] | ((xx % 1.0) * bw < 1.0)
        shade = np.where(mortar, shade + 40.0, shade)
    elif material == "stone":
        bh, bw = 0.45 * ppm, 0.9 * ppm
        yy = (np.arange(h) / bh).astype(int)
        xx = np.arange(w, dtype=np.float32)[None, :] / np.float32(bw) + np.float32(0.37) * (yy[:, None] % 3)
        tone = rng.standard_normal((int(h / bh) + 2, int(w / bw) + 4), dtype=np.float32) * 6.0
        shade = shade + tone[yy[:, None], xx.astype(int)]
        groove = ((np.arange(h) % bh) < 1.2)[:, None] | ((xx % 1.0) * bw < 1.2)
        shade = np.where(groove, shade - 28.0, shade)
    elif material == "panel":
        ph, pw = fac.floor_h * ppm, 1.5 * ppm
        seam = ((np.arange(h) % ph) < 1.5)[:, None] | ((np.arange(w) % pw) < 1.5)[None, :]
        shade = np.where(seam, shade - 35.0, shade * 0.5)
    img += shade[:, :, None]
    return img


def _wear(img: np.ndarray, fac: FacadeParams, rng: np.random.Generator, ppm: float) -> None:
    """Rain streaks below sills and dirt near the ground, scaled by the building's wear."""
    h, w = img.shape[:2]
    streak = rng.random((1, max(2, int(w / ppm * 5))), dtype=np.float32)
    streak = cv2.resize(streak, (w, h), interpolation=cv2.INTER_LINEAR)
    fade = _noise(rng, h, w, ppm, 2.0, 1.0)
    dirt = fac.wear * 30.0 * np.clip(streak - 0.55, 0, 1) * (1.0 + 0.5 * fade)
    ground = np.clip(1.0 - (h - np.arange(h, dtype=np.float32)) / (0.6 * ppm), 0, 1)[:, None]
    img -= (dirt + fac.wear * 35.0 * ground)[:, :, None]


def _text(img: np.ndarray, text: str, org: tuple[int, int], font: int, scale: float, ink, thick: int) -> None:
    """putText on a float image: OpenCV 5 draws text on 8-bit images only, so draw into a uint8 patch."""
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    x0, y0 = max(0, org[0] - 2), max(0, org[1] - th - 2)
    x1, y1 = min(img.shape[1], org[0] + tw + 2), min(img.shape[0], org[1] + base + 2)
    if x1 <= x0 or y1 <= y0:
        return
    patch = np.clip(img[y0:y1, x0:x1], 0, 255).astype(np.uint8)
    cv2.putText(patch, text, (org[0] - x0, org[1] - y0), font, scale, ink, thick, cv2.LINE_AA)
    img[y0:y1, x0:x1] = patch


def _rect(img, x0, y0, x1, y1, colour) -> None:
    cv2.rectangle(img, (int(x0), int(y0)), (int(x1), int(y1)), tuple(float(c) for c in colour), -1)


def _window(img, rng, x0, y0, x1, y1, fac: FacadeParams, ppm: float, door: bool) -> None:
    """One window: frame, glass with its own reflection and interior, curtains, muntins, shutters."""
    trim = np.asarray(fac.trim_rgb, float)
    frame = max(1.0, 0.08 * ppm)
    _rect(img, x0 - frame, y0 - frame, x1 + frame, y1 + frame * (2.0 if not door else 1.0), trim * 0.92)
    glass = np.array([45, 55, 68], float) * rng.uniform(0.6, 1.5) + rng.normal(0, 8, 3)
    gx0, gy0, gx1, gy1 = int(x0), int(y0), int(x1), int(y1)
    if gx1 <= gx0 or gy1 <= gy0:
        return
    hh, ww = gy1 - gy0, gx1 - gx0
    ramp = np.linspace(0, 1, hh, dtype=np.float32)[:, None] * rng.uniform(-30, 50) + np.linspace(
        0, 1, ww, dtype=np.float32
    )[None, :] * rng.uniform(-30, 30)
    pane = glass[None, None, :] + ramp[:, :, None]
    if rng.random() < 0.6:  # curtains: a lighter fabric from the top, its own colour and drop
        drop = int(hh * rng.uniform(0.2, 0.9))
        fabric = rng.uniform(120, 235, 3) * (0.9 + 0.1 * np.sin(np.arange(ww) / max(1.0, 0.05 * ppm)))[:, None]
        pane[:drop] = 0.35 * pane[:drop] + 0.65 * fabric[None, :, :]
    if rng.random() < 0.5:  # something indoors: a lamp, plant or picture
        cx, cy, r = rng.uniform(0.2, 0.8) * ww, rng.uniform(0.4, 0.9) * hh, rng.uniform(0.05, 0.2) * ww
        yy, xx = np.ogrid[:hh, :ww]
        blob = ((xx - cx) ** 2 + (yy - cy) ** 2) < r * r
        pane[blob] = rng.uniform(30, 230, 3)
    # windows near a texture's edge are cut off by it: paste only the part inside the image
    h_img, w_img = img.shape[:2]
    cy0, cx0 = max(gy0, 0), max(gx0, 0)
    cy1, cx1 = min(gy1, h_img), min(gx1, w_img)
    if cy1 > cy0 and cx1 > cx0:
        img[cy0:cy1, cx0:cx1] = pane[cy0 - gy0 : cy1 - gy0, cx0 - gx0 : cx1 - gx0]
    if STYLES[fac.style].muntins:
        bar = max(1, int(0.04 * ppm))
        mx = (gx0 + gx1) // 2
        img[gy0:gy1, mx - bar // 2 : mx + bar - bar // 2] = trim
        my = gy0 + int(hh * (0.35 if not door else 0.25))
        img[my - bar // 2 : my + bar - bar // 2, gx0:gx1] = trim
    if rng.random() < fac.shutter_p:
        colour = (
            np.array(STYLES[fac.style].palette[0], float) * 0.4
            + rng.choice([[20, 90, 50], [90, 60, 30], [60, 80, 110]]) * 0.6
        )
        sw = (x1 - x0) * 0.5
        closed = rng.uniform(0, 1)
        for side in (0, 1):
            sx0 = x0 - sw if side == 0 else x1
            _rect(img, sx0, y0, sx0 + sw, y1, colour)
            for k in range(int((y1 - y0) / max(2.0, 0.12 * ppm))):
                yk = y0 + k * max(2.0, 0.12 * ppm)
                cv2.line(img, (int(sx0), int(yk)), (int(sx0 + sw), int(yk)), tuple(float(c) for c in colour * 0.6), 1)
        if closed > 0.75:
            _rect(img, x0, y0, x1, y0 + (y1 - y0) * (closed - 0.5), colour)


def _balcony(img, x0, x1, y_floor, fac: FacadeParams, ppm: float) -> None:
    """Slab with shadow and an iron railing with balusters."""
    slab = max(2, int(0.18 * ppm))
    dark = np.asarray(fac.wall_rgb, float) * 0.55
    _rect(img, x0, y_floor - slab, x1, y_floor, np.asarray(fac.trim_rgb, float) * 0.85)
    _rect(img, x0, y_floor, x1, y_floor + slab * 1.5, dark)
    top = y_floor - slab - 1.0 * ppm
    iron = (38.0, 36.0, 34.0)
    cv2.line(img, (int(x0), int(top)), (int(x1), int(top)), iron, max(1, int(0.05 * ppm)))
    step = max(3.0, 0.12 * ppm)
    x = x0
    while x < x1:
        cv2.line(img, (int(x), int(top)), (int(x), int(y_floor - slab)), iron, 1)
        x += step


def _sign(img, rng, x0, y0, x1, y1, text: str, colour) -> None:
    """A shop sign: a board with the shop's own name fitted to its height."""
    colour = np.asarray(colour, float)
    _rect(img, x0, y0, x1, y1, colour)
    ink = (245.0, 240.0, 230.0) if colour.mean() < 128 else (25.0, 25.0, 30.0)
    font = [cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_TRIPLEX][int(rng.integers(3))]
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, 2)
    scale = min((y1 - y0) * 0.7 / max(th, 1), (x1 - x0) * 0.92 / max(tw, 1))
    if scale <= 0.05:
        return
    thick = max(1, int(scale * 2))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
    org = (int((x0 + x1 - tw) / 2), int((y0 + y1 + th) / 2))
    _text(img, text, org, font, scale, ink, thick)


def _ground_floor(img, rng, fac: FacadeParams, ppm: float, width_m: float, wall_key: int) -> None:
    """Shop fronts (glass, goods, signs, awnings) or a residential entrance with barred windows."""
    h, w = img.shape[:2]
    top = h - fac.ground_h * ppm
    _rect(img, 0, top - 0.25 * ppm, w, top, np.asarray(fac.trim_rgb, float) * 0.9)
    if fac.shop and width_m > 3.0:
        units = max(1, int(width_m // rng.uniform(4.5, 7.5)))
        uw = w / units
        for k in range(units):
            ux0, ux1 = k * uw + 0.3 * ppm, (k + 1) * uw - 0.3 * ppm
            gy0 = top + 1.0 * ppm
            _rect(img, ux0, gy0, ux1, h - 0.15 * ppm, (35, 40, 45))
            for _ in range(int(rng.integers(6, 18))):  # goods on display
                gx, gy = rng.uniform(ux0, ux1), rng.uniform(gy0 + 0.6 * ppm, h - 0.4 * ppm)
                s = rng.uniform(0.1, 0.45) * ppm
                _rect(img, gx, gy, min(ux1, gx + s * rng.uniform(0.5, 2)), min(h, gy + s), rng.uniform(20, 240, 3))
            door_x = rng.uniform(ux0, max(ux0 + 1, ux1 - 1.0 * ppm))
            _rect(img, door_x, gy0 + 0.3 * ppm, door_x + 1.0 * ppm, h, (60, 62, 66))
            cv2.rectangle(img, (int(ux0), int(gy0)), (int(ux1), int(h)), (70.0, 70.0, 72.0), max(1, int(0.06 * ppm)))
            text = fac.signs[(wall_key + k) % len(fac.signs)] if fac.signs else ""
            _sign(img, rng, ux0, top + 0.1 * ppm, ux1, gy0 - 0.1 * ppm, text, fac.sign_rgb)
            if rng.random() < 0.4:  # striped awning
                aw = np.asarray(fac.awning_rgb, float)
                stripe = max(2.0, 0.3 * ppm)
                for s_i in range(int((ux1 - ux0) / stripe) + 1):
                    col = aw if s_i % 2 == 0 else (240, 238, 230)
                    _rect(img, ux0 + s_i * stripe, gy0, min(ux1, ux0 + (s_i + 1) * stripe), gy0 + 0.6 * ppm, col)
    else:
        door_w = 1.6 * ppm
        dx = rng.uniform(0.2, 0.8) * max(1.0, w - door_w)
        wood = np.array([92, 62, 40], float) * rng.uniform(0.7, 1.3)
        _rect(img, dx - 0.15 * ppm, top + 0.5 * ppm, dx + door_w + 0.15 * ppm, h, np.asarray(fac.trim_rgb) * 0.8)
        _rect(img, dx, top + 0.65 * ppm, dx + door_w, h, wood)
        for py in (0.3, 0.6):
            for px in (0.12, 0.56):
                _rect(
                    img,
                    dx + px * door_w,
                    top + (0.9 + py * 2.5) * ppm,
                    dx + (px + 0.32) * door_w,
                    top + (1.5 + py * 2.5) * ppm,
                    wood * 0.75,
                )
        _text(
            img,
            str(int(rng.integers(1, 200))),
            (int(dx + door_w * 0.35), int(top + 0.55 * ppm)),
            cv2.FONT_HERSHEY_SIMPLEX,
            max(0.3, 0.012 * ppm),
            (240, 240, 240),
            1,
        )
        x = 0.8 * ppm
        while x + fac.window_w * ppm < w - 0.5 * ppm:
            if not (dx - 1.2 * ppm < x < dx + door_w + 0.3 * ppm):
                y0 = top + 1.2 * ppm
                _window(img, rng, x, y0, x + fac.window_w * ppm * 0.8, y0 + 1.4 * ppm, fac, ppm, door=False)
                for k in range(5):
                    bx = x + (k + 0.5) * fac.window_w * ppm * 0.16
                    cv2.line(img, (int(bx), int(y0)), (int(bx), int(y0 + 1.4 * ppm)), (40.0, 40.0, 40.0), 1)
            x += fac.spacing * ppm


def texture_shape(width_m: float, height_m: float, ppm: float) -> tuple[int, int]:
    """(rows, columns) of a wall's texture at `ppm` pixels per metre."""
    return max(2, int(round(height_m * ppm))), max(2, int(round(width_m * ppm)))


def facade_texture(
    fac: FacadeParams, width_m: float, height_m: float, wall_key: int, ppm: float, blank: bool = False
) -> np.ndarray:
    """RGBA texture of one wall (row 0 = roof line), deterministic from the building seed and the wall index.

    Each element draws from its own random stream with counts fixed in metres, so a texture generated at a
    lower `ppm` (a coarser level of detail) shows the same windows, curtains and signs. `blank` draws a party
    wall: material and wear only.
    """
    streams = [np.random.default_rng([fac.seed, wall_key, k]) for k in range(4)]
    h, w = texture_shape(width_m, height_m, ppm)
    img = _material(fac, streams[0], h, w, ppm)
    _wear(img, fac, streams[1], ppm)
    rng = streams[2]
    trim = np.asarray(fac.trim_rgb, float)
    _rect(img, 0, 0, w, 0.55 * ppm, trim * 0.95)  # cornice
    if not blank:
        for k in range(int(width_m / 0.3) + 1):  # dentils under the cornice
            x = k * 0.3 * ppm
            _rect(img, x, 0.55 * ppm, x + 0.15 * ppm, 0.72 * ppm, trim * 0.75)
    if not blank and width_m >= 2.0 and height_m > fac.ground_h + 1.5:
        upper = height_m - fac.ground_h - 0.8
        floors = max(0, int(upper // fac.floor_h))
        cols = max(1, int((width_m - 0.8) // fac.spacing))
        margin = (width_m - cols * fac.spacing) / 2.0
        for f in range(floors):
            y_floor = h - (fac.ground_h + f * fac.floor_h) * ppm  # the floor line of this storey (pixels)
            balcony = rng.random() < fac.balcony_p and f < floors - 1
            cv2.line(
                img, (0, int(y_floor)), (w, int(y_floor)), tuple(float(c) for c in trim * 0.85), max(1, int(0.1 * ppm))
            )
            for c in range(cols):
                cx = (margin + (c + 0.5) * fac.spacing) * ppm
                ww = fac.window_w * ppm
                wh = (fac.window_h + (0.6 if balcony else 0.0)) * ppm
                y1 = y_floor - (0.15 if balcony else 0.9) * ppm
                _window(img, rng, cx - ww / 2, y1 - wh, cx + ww / 2, y1, fac, ppm, door=balcony)
                if balcony and STYLES[fac.style].name != "modern":
                    _balcony(img, cx - ww / 2 - 0.35 * ppm, cx + ww / 2 + 0.35 * ppm, y_floor, fac, ppm)
            if balcony and STYLES[fac.style].name == "modern":
                _balcony(img, 0, w, y_floor, fac, ppm)
        _ground_floor(img, rng, fac, ppm, width_m, wall_key)
    img += streams[3].standard_normal((h, w, 1), dtype=np.float32) * np.float32(2.5)
    np.clip(img, 0, 255, out=img)
    return cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2RGBA)  # opaque alpha


# Carriageway half-widths in metres by OSM highway class (the rest of the street is sidewalk).
ROAD_HALF_WIDTH = {
    "motorway": 9.0,
    "trunk": 8.0,
    "primary": 6.0,
    "secondary": 5.5,
    "tertiary": 5.0,
    "residential": 4.5,
    "unclassified": 4.0,
    "living_street": 2.5,
    "service": 2.5,
}


def road_half_width(highway) -> float:
    """Carriageway half-width for an edge's highway tag (lists take their first entry)."""
    if isinstance(highway, list | tuple):
        highway = highway[0] if highway else ""
    return ROAD_HALF_WIDTH.get(str(highway).replace("_link", ""), 4.0)


def ground_texture(
    mapdata: MapData, origin: np.ndarray, seed: int, margin_m: float = 80.0, max_px: int = 4096
) -> tuple[np.ndarray, tuple[float, float, float, float], float]:
    """Top-down RGBA texture of sidewalks, asphalt, lane marks and zebra crossings.

    Returns (texture, (x0, y0, x1, y1) extent relative to `origin`, pixels per metre).
    """
    rng = np.random.default_rng([seed, 7])
    bx0, by0, bx1, by1 = mapdata.bounds()
    x0, y0 = bx0 - origin[0] - margin_m, by0 - origin[1] - margin_m
    x1, y1 = bx1 - origin[0] + margin_m, by1 - origin[1] + margin_m
    ppm = min(10.0, max_px / max(x1 - x0, y1 - y0))
    w, h = int((x1 - x0) * ppm), int((y1 - y0) * ppm)

    def px(xy: np.ndarray) -> np.ndarray:
        """World points [N,2] -> texture pixels (north up)."""
        xy = np.asarray(xy, float)
        return np.stack([(xy[:, 0] - origin[0] - x0) * ppm, (y1 - (xy[:, 1] - origin[1])) * ppm], 1)

    img = np.empty((h, w, 3), np.float32)
    img[:] = (168, 164, 158)
    img += (_noise(rng, h, w, ppm, 3.0, 8.0) + _noise(rng, h, w, ppm, 0.4, 5.0))[:, :, None]
    road_polys = []
    for _, _, d in mapdata.roads.edges(data=True):
        road_polys.append(d["geometry"].buffer(road_half_width(d.get("highway")), cap_style="flat"))
    nodes = [
        shapely.Point(dd["x"], dd["y"]).buffer(road_half_width("residential") + 0.5)
        for _, dd in mapdata.roads.nodes(data=True)
        if mapdata.roads.degree(_) >= 2
    ]
    roads = shapely.unary_union(road_polys + nodes)
    mask = np.zeros((h, w), np.uint8)
    for poly in shapely.get_parts(roads):
        cv2.fillPoly(
            mask, [np.round(px(np.asarray(poly.exterior.coords)[:, :2]) * 16).astype(np.int32)], 255, cv2.LINE_AA, 4
        )
        for hole in poly.interiors:
            cv2.fillPoly(mask, [np.round(px(np.asarray(hole.coords)[:, :2]) * 16).astype(np.int32)], 0, cv2.LINE_AA, 4)
    curb = cv2.dilate(mask, np.ones((3, 3), np.uint8)) > 0
    asphalt = np.full((h, w, 3), (72, 72, 75), np.float32) + _noise(rng, h, w, ppm, 0.5, 6.0)[:, :, None]
    a = (mask.astype(np.float32) / 255.0)[:, :, None]
    img = img * (1 - a) + asphalt * a
    img[curb & (mask < 250)] *= 0.75
    paint = (232.0, 230.0, 222.0)
    for _, _, d in mapdata.roads.edges(data=True):
        line = d["geometry"]
        L = line.length
        half = road_half_width(d.get("highway"))
        for s in np.arange(half + 6.0, L - half - 6.0, 6.0):  # dashed centre line, kept off the junctions
            p, q = px(np.asarray([line.interpolate(s).coords[0], line.interpolate(min(L, s + 3.0)).coords[0]]))
            cv2.line(img, tuple(np.int32(p)), tuple(np.int32(q)), paint, max(1, int(0.15 * ppm)))
        for s0, sgn in ((half + 1.5, 1.0), (L - half - 1.5, -1.0)):  # zebra crossings near both ends
            if L < 2 * half + 8.0:
                continue
            a0, a1 = np.asarray(line.interpolate(s0).coords[0]), np.asarray(line.interpolate(s0 + sgn).coords[0])
            t = (a1 - a0) / max(1e-6, np.linalg.norm(a1 - a0))
            nrm = np.array([-t[1], t[0]])
            for k in np.arange(-half + 0.5, half - 0.5, 1.0):
                c = a0 + nrm * k
                quad = np.asarray([c - nrm * 0.25, c + nrm * 0.25, c + nrm * 0.25 + t * 3.0, c - nrm * 0.25 + t * 3.0])
                cv2.fillConvexPoly(img, np.int32(px(quad)), paint)
    rgba = np.empty((h, w, 4), np.uint8)
    rgba[:, :, :3] = np.clip(img, 0, 255).astype(np.uint8)
    rgba[:, :, 3] = 255
    return rgba, (x0, y0, x1, y1), ppm
