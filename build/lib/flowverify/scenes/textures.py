"""Packaging-like textures: colour panels, a brand name and product text, a logo, a barcode and
a photo patch from a real image. A *family* shares brand, logo and layout; its members differ
in colours and product name: the look-alikes that fool SIFT in the paper."""

from __future__ import annotations

import cv2
import numpy as np

TEX_W, TEX_H = 512, 256
_SYLLABLES = (
    "ka",
    "lo",
    "mi",
    "zen",
    "tro",
    "vi",
    "sa",
    "por",
    "nu",
    "del",
    "ax",
    "ri",
    "bo",
    "qua",
    "fe",
)
_PRODUCTS = (
    "ORIGINAL",
    "LIGHT",
    "CLASSIC",
    "EXTRA",
    "FAMILY",
    "GOLD",
    "FRESH",
    "ZERO",
    "CRUNCH",
    "MILD",
)


def _word(rng: np.random.Generator, n: int) -> str:
    return "".join(rng.choice(_SYLLABLES, n)).upper()


def family_spec(rng: np.random.Generator) -> dict:
    """What members of one family share."""
    return {
        "brand": _word(rng, int(rng.integers(2, 4))),
        "logo": int(rng.integers(0, 3)),
        "layout": int(rng.integers(0, 2)),
        "font": int(
            rng.choice(
                [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX]
            )
        ),
        "seed": int(rng.integers(1 << 30)),
    }


def texture(spec: dict, member: int, photo: np.ndarray | None) -> np.ndarray:
    """The texture ``[256 x 512 x 3] uint8`` of member ``member`` of a family."""
    shared = np.random.default_rng(spec["seed"])
    own = np.random.default_rng([spec["seed"], member])
    base = own.integers(30, 230, 3)
    accent = 255 - base
    tex = np.empty((TEX_H, TEX_W, 3), np.uint8)
    tex[:] = base
    band_y = int(shared.integers(60, 150))
    tex[band_y : band_y + 40] = accent
    _panels(tex, shared, own)
    if photo is not None:
        ph = cv2.resize(photo, (110, 90), interpolation=cv2.INTER_AREA)
        x0 = 20 if spec["layout"] == 0 else TEX_W - 140
        tex[150:240, x0 : x0 + 110] = ph
    cx = TEX_W // 4 if spec["layout"] == 0 else 3 * TEX_W // 4
    logo_colour = tuple(int(c) for c in shared.integers(0, 255, 3))
    _logo(tex, spec["logo"], cx, logo_colour, tuple(int(c) for c in base))
    dark = (20, 20, 20) if base.mean() > 128 else (235, 235, 235)
    cv2.putText(
        tex,
        spec["brand"],
        (cx - 110 if spec["layout"] == 0 else cx - 250, band_y + 32),
        spec["font"],
        1.1,
        dark,
        2,
        cv2.LINE_AA,
    )
    product = _PRODUCTS[(member * 3 + spec["seed"]) % len(_PRODUCTS)]
    cv2.putText(
        tex, product, (TEX_W // 2 - 60, band_y - 12), spec["font"], 0.8, dark, 2, cv2.LINE_AA
    )
    _barcode(tex, shared.integers(1, 4, 40), TEX_W - 170 if spec["layout"] == 0 else 170)
    return tex


def _panels(tex: np.ndarray, shared: np.random.Generator, own: np.random.Generator) -> None:
    """Three rectangles: their places and sizes from the family's generator, their colours the
    member's own."""
    for _ in range(3):
        x0 = int(shared.integers(0, TEX_W - 80))
        y0 = int(shared.integers(0, TEX_H - 60))
        cv2.rectangle(
            tex,
            (x0, y0),
            (x0 + int(shared.integers(30, 120)), y0 + int(shared.integers(20, 60))),
            tuple(int(c) for c in own.integers(0, 255, 3)),
            -1,
        )


def _logo(tex: np.ndarray, kind: int, cx: int, colour: tuple, base: tuple) -> None:
    """The family's logo centred at ``(cx, 60)``: a ring (0), a star (1) or a struck square."""
    if kind == 0:
        cv2.circle(tex, (cx, 60), 32, colour, -1)
        cv2.circle(tex, (cx, 60), 18, base, -1)
    elif kind == 1:
        pts = np.array(
            [
                [cx + 34 * np.cos(a), 60 + 34 * np.sin(a)]
                for a in np.linspace(-np.pi / 2, 3.5 * np.pi, 11)[:10]
            ]
        )
        star = np.array(
            [p if i % 2 == 0 else (p - [cx, 60]) * 0.45 + [cx, 60] for i, p in enumerate(pts)],
            np.int32,
        )
        cv2.fillPoly(tex, [star], colour)
    else:
        cv2.rectangle(tex, (cx - 30, 30), (cx + 30, 90), colour, -1)
        cv2.line(tex, (cx - 30, 90), (cx + 30, 30), base, 6)


def _barcode(tex: np.ndarray, bars: np.ndarray, x: int) -> None:
    """A barcode from ``x``: dark bars and gaps of the widths ``bars`` in turn (the family
    shares them, as a brand line does)."""
    for k, wdt in enumerate(bars):
        if k % 2 == 0:
            cv2.rectangle(tex, (x, 200), (x + int(wdt) - 1, 240), (10, 10, 10), -1)
        x += int(wdt)
