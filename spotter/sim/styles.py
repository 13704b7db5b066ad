"""Facade styles: a small set of architectural styles, and per-building parameters drawn from them.

Styles repeat across a city (neighbouring streets look alike, as in a real grid); each building still
gets its own colours, window rhythm, shop signs and noise seed, so local features are distinctive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spotter.mapdata import MapData


@dataclass(frozen=True)
class Style:
    """An architectural style: material, palette and proportions that buildings of the style share."""

    name: str
    material: str
    palette: tuple[tuple[int, int, int], ...]
    trim: tuple[int, int, int]
    floor_h: tuple[float, float]
    window_w: tuple[float, float]
    window_h: tuple[float, float]
    spacing: tuple[float, float]
    balcony_p: float
    shutter_p: float
    shop_p: float
    muntins: bool


STYLES: tuple[Style, ...] = (
    Style(
        "modernista",
        "stucco",
        ((222, 205, 170), (232, 214, 190), (205, 185, 150), (226, 196, 160)),
        (240, 235, 220),
        (3.3, 3.6),
        (1.2, 1.5),
        (2.1, 2.5),
        (3.2, 3.8),
        0.8,
        0.3,
        0.8,
        True,
    ),
    Style(
        "brick",
        "brick",
        ((150, 72, 52), (130, 60, 45), (165, 90, 62), (120, 70, 55)),
        (225, 220, 210),
        (3.0, 3.2),
        (1.1, 1.3),
        (1.6, 1.9),
        (2.6, 3.2),
        0.2,
        0.0,
        0.5,
        True,
    ),
    Style(
        "ashlar",
        "stone",
        ((198, 186, 160), (184, 172, 150), (210, 200, 178)),
        (228, 222, 205),
        (3.3, 3.7),
        (1.2, 1.4),
        (2.0, 2.4),
        (3.0, 3.6),
        0.6,
        0.1,
        0.7,
        False,
    ),
    Style(
        "modern",
        "panel",
        ((150, 152, 155), (120, 124, 128), (188, 186, 180), (90, 96, 104)),
        (60, 62, 66),
        (3.0, 3.2),
        (2.0, 2.8),
        (1.8, 2.2),
        (2.4, 3.2),
        0.3,
        0.0,
        0.6,
        False,
    ),
    Style(
        "pastel",
        "stucco",
        ((214, 160, 98), (200, 120, 100), (225, 190, 120), (190, 150, 120), (170, 140, 110)),
        (235, 228, 210),
        (2.9, 3.2),
        (0.9, 1.1),
        (1.5, 1.8),
        (2.4, 3.0),
        0.5,
        0.7,
        0.5,
        False,
    ),
    Style(
        "nordic",
        "stucco",
        ((222, 196, 120), (200, 180, 150), (215, 210, 200), (170, 190, 200), (205, 150, 120)),
        (245, 242, 235),
        (3.2, 3.5),
        (1.1, 1.3),
        (1.8, 2.1),
        (2.6, 3.2),
        0.15,
        0.0,
        0.45,
        True,
    ),
)

# Style mixture per layout: which styles a district is built from (weights over STYLES).
_LAYOUT_STYLES = {
    "eixample": (0.45, 0.12, 0.33, 0.08, 0.02, 0.0),
    "oldtown": (0.05, 0.15, 0.25, 0.0, 0.55, 0.0),
    "helsinki": (0.0, 0.15, 0.15, 0.25, 0.0, 0.45),
}
_DEFAULT_MIX = (0.15, 0.2, 0.15, 0.25, 0.1, 0.15)

_SHOP_WORDS = (
    "BAR",
    "CAFE",
    "FORN",
    "HOTEL",
    "FARMACIA",
    "BANC",
    "MODA",
    "OPTICA",
    "LLIBRES",
    "KIOSK",
    "PIZZA",
    "SUSHI",
    "FLORS",
    "BOTIGA",
    "TAPAS",
    "GELATS",
    "JOIERIA",
    "FRUITA",
    "PELUQUERIA",
    "BIKES",
)
_SYLLABLES = ("ka", "ro", "mi", "sol", "ta", "ne", "vi", "lu", "ber", "ga", "no", "ri", "sa", "tor", "mar", "el")


@dataclass
class FacadeParams:
    """Everything the texture generator needs for one building (JSON-serialisable)."""

    style: int
    seed: int
    wall_rgb: list[int]
    trim_rgb: list[int]
    floor_h: float
    ground_h: float
    window_w: float
    window_h: float
    spacing: float
    balcony_p: float
    shutter_p: float
    shop: bool
    signs: list[str]
    sign_rgb: list[int]
    awning_rgb: list[int]
    wear: float


def _shop_name(rng: np.random.Generator) -> str:
    word = _SHOP_WORDS[int(rng.integers(len(_SHOP_WORDS)))]
    name = "".join(_SYLLABLES[int(i)] for i in rng.integers(len(_SYLLABLES), size=int(rng.integers(2, 4))))
    return f"{word} {name.upper()}" if rng.random() < 0.7 else f"{name.upper()} {int(rng.integers(1, 99))}"


def draw_facade(style_idx: int, rng: np.random.Generator) -> FacadeParams:
    """Per-building parameters: the style's ranges, jittered colours and unique shop signs."""
    st = STYLES[style_idx]
    base = np.array(st.palette[int(rng.integers(len(st.palette)))], float)
    wall = np.clip(base + rng.normal(0, 8, 3), 0, 255).astype(int).tolist()
    shop = bool(rng.random() < st.shop_p)
    return FacadeParams(
        style=style_idx,
        seed=int(rng.integers(2**31 - 1)),
        wall_rgb=wall,
        trim_rgb=list(st.trim),
        floor_h=round(float(rng.uniform(*st.floor_h)), 2),
        ground_h=round(float(rng.uniform(3.8, 4.8)), 2),
        window_w=round(float(rng.uniform(*st.window_w)), 2),
        window_h=round(float(rng.uniform(*st.window_h)), 2),
        spacing=round(float(rng.uniform(*st.spacing)), 2),
        balcony_p=st.balcony_p,
        shutter_p=st.shutter_p,
        shop=shop,
        signs=[_shop_name(rng) for _ in range(4)] if shop else [],
        sign_rgb=rng.integers(20, 235, 3).tolist(),
        awning_rgb=rng.integers(30, 220, 3).tolist(),
        wear=round(float(rng.uniform(0.1, 0.9)), 2),
    )


def assign_facades(mapdata: MapData, layout: str, seed: int) -> list[FacadeParams]:
    """One FacadeParams per building, styles drawn from the layout's mixture (deterministic from the seed)."""
    rng = np.random.default_rng([seed, 104729])
    mix = np.asarray(_LAYOUT_STYLES.get(layout, _DEFAULT_MIX), float)
    mix = mix / mix.sum()
    out = []
    for _ in mapdata.buildings:
        style = int(rng.choice(len(STYLES), p=mix))
        out.append(draw_facade(style, rng))
    return out
