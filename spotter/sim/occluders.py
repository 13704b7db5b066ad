"""Dynamic and street-furniture occluders (cars, people, trees) as textured planar quads with alpha.

A car is a box of five quads; people and trees are two crossed billboards, which reads as a volume
from every side at street level. Each occluder is deterministic from its seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from spotter.errors import InputError


@dataclass(frozen=True)
class Occluder:
    """One object in front of the facades: kind ('car', 'person', 'tree'), ground position (world), size."""

    kind: str
    x: float
    y: float
    heading_deg: float
    length: float
    width: float
    height: float
    seed: int


@dataclass
class Quad:
    """A textured planar rectangle: top-left corner, right and down edge vectors (world), RGBA texture."""

    top_left: np.ndarray
    right: np.ndarray
    down: np.ndarray
    texture: np.ndarray


_PPM = 40.0


def _car_side(rng: np.random.Generator, length: float, height: float, colour: np.ndarray) -> np.ndarray:
    w, h = int(length * _PPM), int(height * _PPM)
    img = np.zeros((h, w, 4), np.uint8)
    body = tuple(int(c) for c in colour) + (255,)
    roof_y = int(h * 0.45)
    cv2.rectangle(img, (0, roof_y), (w - 1, int(h * 0.85)), body, -1)
    cabin = np.array([[int(w * 0.22), roof_y], [int(w * 0.32), 2], [int(w * 0.7), 2], [int(w * 0.82), roof_y]])
    cv2.fillConvexPoly(img, cabin, body)
    glass = (40, 50, 60, 255)
    inner = np.array([[int(w * 0.26), roof_y - 3], [int(w * 0.34), 8], [int(w * 0.68), 8], [int(w * 0.78), roof_y - 3]])
    cv2.fillConvexPoly(img, inner, glass)
    cv2.line(img, (int(w * 0.5), 8), (int(w * 0.5), roof_y), body, 3)
    for cx in (0.2, 0.8):
        cv2.circle(img, (int(w * cx), int(h * 0.84)), int(h * 0.16), (20, 20, 22, 255), -1)
        cv2.circle(img, (int(w * cx), int(h * 0.84)), int(h * 0.08), (150, 150, 155, 255), -1)
    noise = rng.normal(0, 4, (h, w, 1))
    img[:, :, :3] = np.clip(img[:, :, :3] + noise, 0, 255).astype(np.uint8)
    return img


def _car_end(length: float, height: float, colour: np.ndarray, front: bool) -> np.ndarray:
    w, h = int(length * _PPM), int(height * _PPM)
    img = np.zeros((h, w, 4), np.uint8)
    body = tuple(int(c) for c in colour) + (255,)
    cv2.rectangle(img, (0, int(h * 0.45)), (w - 1, int(h * 0.9)), body, -1)
    cv2.rectangle(img, (int(w * 0.12), 2), (int(w * 0.88), int(h * 0.45)), (40, 50, 60, 255), -1)
    lamp = (235, 235, 210, 255) if front else (200, 30, 30, 255)
    for cx in (0.15, 0.85):
        cv2.circle(img, (int(w * cx), int(h * 0.58)), max(2, int(h * 0.06)), lamp, -1)
    return img


def _person(rng: np.random.Generator, height: float, width: float) -> np.ndarray:
    w, h = int(width * _PPM), int(height * _PPM)
    img = np.zeros((h, w, 4), np.uint8)
    skin = tuple(int(v) for v in rng.uniform(90, 230, 1).repeat(3) * np.array([1.0, 0.8, 0.65])) + (255,)
    shirt = tuple(int(v) for v in rng.uniform(20, 230, 3)) + (255,)
    trousers = tuple(int(v) for v in rng.uniform(20, 120, 3)) + (255,)
    cv2.ellipse(img, (w // 2, int(h * 0.07)), (int(w * 0.16), int(h * 0.065)), 0, 0, 360, skin, -1)
    cv2.ellipse(img, (w // 2, int(h * 0.3)), (int(w * 0.38), int(h * 0.17)), 0, 0, 360, shirt, -1)
    cv2.rectangle(img, (int(w * 0.3), int(h * 0.45)), (int(w * 0.48), h - 1), trousers, -1)
    cv2.rectangle(img, (int(w * 0.52), int(h * 0.45)), (int(w * 0.7), h - 1), trousers, -1)
    return img


def _tree(rng: np.random.Generator, height: float, width: float) -> np.ndarray:
    w, h = int(width * _PPM * 0.5), int(height * _PPM * 0.5)
    img = np.zeros((h, w, 4), np.uint8)
    trunk_w = max(2, int(w * 0.08))
    cv2.rectangle(img, (w // 2 - trunk_w, int(h * 0.4)), (w // 2 + trunk_w, h - 1), (80, 62, 45, 255), -1)
    leaf = np.array([55, 95, 40]) * rng.uniform(0.7, 1.3)
    for _ in range(90):
        cx, cy = rng.normal(w / 2, w * 0.2), rng.normal(h * 0.32, h * 0.13)
        r = int(rng.uniform(0.05, 0.12) * w)
        col = tuple(int(v) for v in np.clip(leaf * rng.uniform(0.6, 1.4), 0, 255)) + (255,)
        cv2.circle(img, (int(cx), int(cy)), r, col, -1)
    return img


def _axes(heading_deg: float) -> tuple[np.ndarray, np.ndarray]:
    th = math.radians(heading_deg)
    fwd = np.array([math.sin(th), math.cos(th), 0.0])
    right = np.array([math.cos(th), -math.sin(th), 0.0])
    return fwd, right


@lru_cache(maxsize=1024)
def occluder_textures(kind: str, length: float, width: float, height: float, seed: int) -> tuple[np.ndarray, ...]:
    """The RGBA textures of an occluder, cached: a moving car keeps its look from frame to frame."""
    rng = np.random.default_rng(seed)
    if kind == "car":
        palette = [[200, 200, 205], [30, 30, 35], [150, 20, 25], [40, 60, 120], [120, 125, 130], [230, 230, 225]]
        colour = np.clip(np.asarray(palette[int(rng.integers(len(palette)))], float) + rng.normal(0, 8, 3), 0, 255)
        side = _car_side(rng, length, height, colour)
        roof = np.zeros((max(2, int(width * 10)), max(2, int(length * 10)), 4), np.uint8)
        roof[:] = tuple(int(c * 0.85) for c in colour) + (255,)
        roof[:, : roof.shape[1] // 4, 3] = 0  # the bonnet and boot sit lower than the roof: leave them open
        roof[:, -roof.shape[1] // 5 :, 3] = 0
        front, rear = _car_end(width, height, colour, True), _car_end(width, height, colour, False)
        return side, side[:, ::-1].copy(), front, rear, roof
    if kind not in _BILLBOARDS:
        raise InputError(f"unknown occluder kind '{kind}' (car, person, tree)")
    return (_BILLBOARDS[kind](rng, height, width),)


_BILLBOARDS = {"person": _person, "tree": _tree}


def occluder_quads(occ: Occluder) -> list[Quad]:
    """The planar pieces of one occluder, textured (world coordinates, z up from the ground)."""
    tex = occluder_textures(occ.kind, occ.length, occ.width, occ.height, occ.seed)
    fwd, right = _axes(occ.heading_deg)
    base = np.array([occ.x, occ.y, 0.0])
    up = np.array([0.0, 0.0, occ.height])
    if occ.kind == "car":
        L, W = occ.length * fwd, occ.width * right
        c0 = base - L / 2 - W / 2  # rear-left corner on the ground
        return [
            Quad(c0 + W + up, L, -up, tex[0]),  # right side, rear to front
            Quad(c0 + L + up, -L, -up, tex[1]),  # left side, front to rear
            Quad(c0 + L + W + up, -W, -up, tex[2]),
            Quad(c0 + up, W, -up, tex[3]),
            Quad(c0 + W + up * 0.98, L, -W, tex[4]),
        ]
    return [Quad(base - axis * occ.width / 2 + up, axis * occ.width, -up, tex[0]) for axis in (right, fwd)]
