"""Shading of the synthetic hall: surface colours, gate livery, and the camera's response.

Colours are linear RGB (about 0-1, lamps and windows brighter). Every texture is a
deterministic function of the surface coordinates and a seed (:func:`hash01`), so the same
scene renders the same pixels in any process. :func:`finish` turns the linear image into
the camera's uint8 output: exposure, white balance, vignette, tone curve, then this frame's
motion blur and sensor noise; :class:`Photometric` makes those harder (darker, more blur,
more noise) for generalisation tests, its defaults changing nothing.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from gatejax.data.scenes import GATE_BAR_M, GATE_OUTER_M, Panel

NAVY = np.array([0.07, 0.10, 0.30], np.float32)
WHITE = np.array([0.92, 0.92, 0.90], np.float32)


def hash01(*ints) -> np.ndarray:
    """A cheap deterministic hash of integer arrays to [0, 1)."""
    h = np.uint32(2166136261)
    for v in ints:
        h = (h ^ np.asarray(v).astype(np.int64).astype(np.uint32)) * np.uint32(16777619)
        h = h ^ (h >> np.uint32(13))
    return (h & np.uint32(0xFFFFFF)).astype(np.float32) / np.float32(0x1000000)


def floor_color(px, py, room):
    tile = room["floor_tile"]
    ix, iy = np.floor(px / tile), np.floor(py / tile)
    base = room["floor"] * (0.85 + 0.3 * hash01(ix, iy, room["seed"]))[:, None]
    fx, fy = px / tile - ix, py / tile - iy
    seam = (np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy)) * tile) < 0.02
    col = np.where(seam[:, None], base * 0.6, base)
    # painted tape lines along the hall
    tape = np.abs(((py + room["tape_off"]) % room["tape_every"]) - 0.0) < 0.05
    col = np.where(tape[:, None], room["tape"], col)
    stains = 0.9 + 0.1 * np.sin(px * 0.7 + room["seed"]) * np.sin(py * 0.9)
    return col * stains[:, None]


def ceiling_color(px, py, room):
    col = np.broadcast_to(room["ceiling"], (px.shape[0], 3)).copy()
    beam = (np.abs((px % 3.0) - 1.5) < 0.12) | (np.abs((py % 4.0) - 2.0) < 0.08)
    col[beam] *= 0.45
    lx, ly = (px % room["light_dx"]) / room["light_dx"], (py % 4.0) / 4.0
    lamp = (np.abs(lx - 0.5) < 0.06) & (np.abs(ly - 0.5) < 0.25)
    col[lamp] = 3.0
    sky = (np.abs(py) < 2.0) & (np.abs((px % 8.0) - 4.0) < 1.2)
    col[sky & ~beam] = np.array([1.6, 1.7, 1.9], np.float32)
    return col


def wall_color(u, z, wall_id, room):
    """``u``: horizontal coordinate along the wall, ``z``: height."""
    base = room["walls"][wall_id]
    col = np.broadcast_to(base, (u.shape[0], 3)).copy()
    panel = np.floor(u / 1.2)
    col *= (0.9 + 0.15 * hash01(panel, wall_id, room["seed"]))[:, None]
    seam = np.abs(u / 1.2 - panel - 0.5) > 0.48
    col[seam] *= 0.7
    low = z < 1.0
    col[low] = room["dado"]
    win = (z > 4.0) & (z < 5.8) & (np.abs((u % 5.0) - 2.5) < 1.4)
    col[win] = np.array([1.5, 1.55, 1.7], np.float32)
    # equipment / tables against the walls: boxes from hashed slots
    slot = np.floor(u / 2.5)
    has = hash01(slot, wall_id, room["seed"] + 3) < 0.45
    hgt = 0.6 + 1.4 * hash01(slot, wall_id, room["seed"] + 5)
    box = has & (z < hgt) & (np.abs(u / 2.5 - slot - 0.5) < 0.35)
    tint = hash01(slot, wall_id, room["seed"] + 9)
    boxcol = np.stack([0.25 + 0.5 * tint, 0.25 + 0.3 * (1 - tint), 0.2 + 0.2 * tint], -1)
    col[box] = boxcol[box].astype(np.float32)
    return col


def gate_color(a, b, rng_seed):
    """Colour of gate-frame points at local coords ``a`` (along, m) and ``b`` (up, m)."""
    half = GATE_OUTER_M / 2
    col = np.broadcast_to(NAVY, (a.shape[0], 3)).copy()
    aa, bb = np.abs(a), np.abs(b)
    corner = (aa > half - GATE_BAR_M) & (bb > half - GATE_BAR_M)
    n_check = 4
    cell = GATE_BAR_M / n_check
    ci = np.floor((a + half) / cell)
    cj = np.floor((b + half) / cell)
    check = corner & (((ci + cj) % 2) == 0)
    col[check] = WHITE
    # lettering: a 3x5 block font, letters hashed from their slot, on the bars' mid-line
    on_bar = ~corner
    along = np.where(bb > half - GATE_BAR_M, a, b)  # horizontal bars run along a
    across = np.where(bb > half - GATE_BAR_M, bb - (half - GATE_BAR_M / 2), aa - (half - GATE_BAR_M / 2))
    letter_w, letter_h = 0.11, 0.15
    slot = np.floor(along / letter_w)
    fx = np.floor((along / letter_w - slot) * 4)  # 0..3, column 3 = spacing
    fy = np.floor((across / letter_h + 0.5) * 5)  # 0..4 inside the letter band
    inside = (np.abs(across) < letter_h / 2) & (fx < 3) & (np.abs(along) < half - GATE_BAR_M - 0.05)
    bit = hash01(slot, fx, fy, rng_seed) < 0.55
    col[on_bar & inside & bit] = WHITE
    return col


def panel_color(panel: Panel, a: np.ndarray, b: np.ndarray, normal: np.ndarray, light: dict) -> np.ndarray:
    """Lit colour ``(M, 3)`` of a panel's points at local coords ``a`` (along) and ``b`` (up), m."""
    half = GATE_OUTER_M / 2
    if panel.kind == "gate":
        col = gate_color(a, b, panel.seed)
        col[np.abs(b) > half] = np.array([0.55, 0.55, 0.58], np.float32)  # legs
    elif panel.kind == "piece":  # a loose bar of a gate: navy, lettering, a checker end
        col = gate_color(a * (GATE_OUTER_M / max(panel.width, 1e-3)) * 0.5, np.full_like(b, half - GATE_BAR_M / 2), panel.seed)
    elif panel.kind == "person":
        col = np.broadcast_to(panel.color, (a.shape[0], 3)).copy()
        col[b > 0.27 * panel.height] = np.array([0.75, 0.58, 0.45], np.float32)
        col[b < -0.2 * panel.height] *= 0.5
    else:
        stripes = (np.floor((a + b * 0.3) / 0.15) % 2) == 0
        col = np.broadcast_to(panel.color, (a.shape[0], 3)).copy()
        col[stripes] *= 0.7
    lam = light["ambient"] + light["diffuse"] * abs(float(normal @ light["dir"]))
    lam = light["ambient"] + light["diffuse"] * abs(float(normal @ light["dir"]))
    return col * np.float32(lam)


@dataclass(frozen=True)
class Photometric:
    """Harder camera conditions than the training set's, on top of what :func:`finish` draws.

    The defaults change nothing (byte-identical output, the same random draws):

    * ``exposure``: multiplies the drawn gain (0.55-1.35) before the tone curve; < 1 darker.
    * ``blur_prob``: probability of motion blur in a frame (the training set's 0.3).
    * ``blur_extra_px``: added to the drawn blur half-length (1-3 px).
    * ``noise_scale``: multiplies the drawn sensor-noise std (0.005-0.03 of full scale).
    """

    exposure: float = 1.0
    blur_prob: float = 0.3
    blur_extra_px: int = 0
    noise_scale: float = 1.0

    def __post_init__(self):
        if not self.exposure > 0:
            raise ValueError(f"exposure must be > 0, got {self.exposure}")
        if not 0 <= self.blur_prob <= 1:
            raise ValueError(f"blur_prob must be in [0, 1], got {self.blur_prob}")
        if int(self.blur_extra_px) != self.blur_extra_px or self.blur_extra_px < 0:
            raise ValueError(f"blur_extra_px must be a whole number >= 0, got {self.blur_extra_px}")
        if not self.noise_scale >= 0:
            raise ValueError(f"noise_scale must be >= 0, got {self.noise_scale}")

    def is_default(self) -> bool:
        return self == Photometric()

    def to_dict(self) -> dict:
        return asdict(self)


def camera_response(rng: np.random.Generator) -> dict:
    """Camera response of one shot (or one flight): exposure, white balance, vignette, tone."""
    return {
        "gain": rng.uniform(0.55, 1.35),
        "wb": rng.uniform(0.85, 1.15, 3).astype(np.float32),
        "vignette": rng.uniform(0.0, 0.35),
        "gamma": rng.uniform(1.6, 2.6),
        "contrast": rng.uniform(0.75, 1.25),
        "offset": rng.uniform(-0.08, 0.08),
    }


def finish(img_lin: np.ndarray, rng: np.random.Generator, response: dict | None = None,
           photometric: Photometric | None = None) -> np.ndarray:
    """Camera effects on a linear (H, W, 3) image: the response (drawn from ``rng`` unless
    given), then this frame's motion blur and sensor noise (always from ``rng``);
    ``photometric`` (:class:`Photometric`) makes them harder (None: as drawn)."""
    ph = Photometric() if photometric is None else photometric
    h, w, _ = img_lin.shape
    r = camera_response(rng) if response is None else response
    img = img_lin * ((r["gain"] * ph.exposure) * r["wb"])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    img *= (1.0 - r["vignette"] * r2 / 2)[..., None]
    img = np.clip(img, 0, 1) ** np.float32(1 / r["gamma"])
    img = (img - 0.5) * r["contrast"] + 0.5 + r["offset"]
    if rng.random() < ph.blur_prob:  # motion blur along a random direction
        length = int(rng.integers(1, 4)) + int(ph.blur_extra_px)
        k = np.zeros((length * 2 + 1, length * 2 + 1), np.float32)
        ang = rng.uniform(0, math.pi)
        for s in np.linspace(-length, length, 4 * length + 1):
            k[int(round(length + s * math.sin(ang))), int(round(length + s * math.cos(ang)))] = 1.0
        img = cv2.filter2D(img.astype(np.float32), -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)
    img = img + rng.normal(0.0, rng.uniform(0.005, 0.03) * ph.noise_scale, img.shape).astype(np.float32)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
