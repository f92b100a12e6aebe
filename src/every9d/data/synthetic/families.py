"""Parametric object families, each built directly in its canonical frame.

Canonical frame (CONVENTIONS.md): +x LEFT, +y BACK, +z TOP, origin at the centre of the object's
axis-aligned box, metres. Each family reads its category's rule from the paper's supplementary
"Orientations" and puts the parts where the rule's directions say:

| category | rule (LEFT, BACK, TOP) | geometry |
|---|---|---|
| mug | -, along stand grab one hand grab away from function, stand upward | handle at +y (the grab side, away from the drinking function), opening at +z, logo on the +x side |
| chair | -, user backward, stand upward | backrest at +y (the sitter's back), seat facing -y, armrests at +-x |
| car automobile | -, move backward, move upward | front (headlights, grille) at -y, rear (red taillights) at +y, roof at +z |
| shoe | -, user backward, user upward | heel and ankle collar at +y, toe at -y, laces on top-front |
| laptop computer | -, away from user, stand upward | hinge and screen at +y, keyboard and touchpad toward -y (the user) |
| book | -, away from user, user upward | front cover at -y, back cover at +y, text up = +z, spine at -x (a reader facing the cover sees it on their left) |
| banana | -, away from user, stem upward | stem at +z, tip at -z; both ends bend toward +y, the convex middle bulges toward -y (the user) |
| knife | -, away from object, along grab one hand toward function | blade toward +z, handle toward -z, cutting edge at -y (toward the object), spine at +y |
| suitcase | -, toward and away from user (axis), contain or support upward | handle on top (+z), thin axis y; 180-degree symmetric about z |
| spatula | -, toward and away from object (axis), along grab one hand toward function | blade at +z, flat in the x-z plane (normal along y); 180-degree symmetric about z |
| chopping board | along grab two hands left right (axis), -, contain or support upward and downward (axis) | long side along x, thin along z; symmetric under the three 180-degree turns |
| bottle, bowl, apple, table | -, -, contain/support, stem or stand upward | surfaces of revolution (or square tables) about z, opening/stem/top at +z |
| dumbbell | -, -, along grab one hand (axis) | grip along z, weights at both ends; symmetric about z and under the flip |
| rolling pin | along grab two hands left right (axis), -, - | roller and handles along x |
| ball | -, -, - | a sphere |

Every family samples proportions and part shapes from `rng` (real intra-category variation) and uses
colour schemes whose *layout* is fixed per category (car lights, shoe soles, mug logo) while colours vary.
`rest_rotation` is the rotation that sets the object down on the ground in its natural resting pose
(world +z up); e.g. a book lies on its back cover, a knife on its side.
"""

from __future__ import annotations

import colorsys
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from every9d.data.synthetic.shapes import (
    Decal,
    Material,
    PartsBuilder,
    box,
    cylinder,
    ellipsoid,
    lathe,
    prism,
    rot,
    rounded_rect,
    tube,
)
from every9d.errors import InputError

BIG = 10.0  # decal bound meaning "unbounded" along an axis


@dataclass
class ObjectModel:
    """One object instance in its canonical frame.

    Attributes:
        category: LVIS category name, exactly as the orientation rules spell it.
        mesh: trimesh.Trimesh, metres, canonical frame, origin at its axis-aligned box centre.
        face_material: (F,) index into `materials` for every face.
        materials: the instance's materials (textures evaluated in the canonical frame).
        rest_rotation: (3, 3) world-from-object rotation of the natural resting pose (before a yaw).
        params: the sampled shape parameters (for inspection and tests of variation).
    """

    category: str
    mesh: object
    face_material: np.ndarray
    materials: list[Material]
    rest_rotation: np.ndarray
    params: dict = field(default_factory=dict)

    @property
    def extent(self) -> np.ndarray:
        """(3,) full side lengths of the canonical box (tight around the mesh)."""
        v = np.asarray(self.mesh.vertices)
        return v.max(axis=0) - v.min(axis=0)


def _u(rng: np.random.Generator, a: float, b: float) -> float:
    return float(rng.uniform(a, b))


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))


def _rand_color(rng, s=(0.4, 0.9), v=(0.35, 0.9)) -> tuple[float, float, float]:
    return _hsv(rng.uniform(), _u(rng, *s), _u(rng, *v))


def _contrast_color(c, rng) -> tuple[float, float, float]:
    h, s, v = colorsys.rgb_to_hsv(*c)
    return _hsv(h + _u(rng, 0.3, 0.7), _u(rng, 0.3, 0.9), 1.0 - 0.7 * v + 0.1)


def _seed(rng) -> int:
    return int(rng.integers(0, 2**31 - 1))


def _wood(rng, axis=(1.0, 0.0, 0.0), scale=0.01) -> Material:
    c = _hsv(_u(rng, 0.05, 0.1), _u(rng, 0.45, 0.75), _u(rng, 0.35, 0.8))
    c2 = tuple(0.55 * x for x in c)
    return Material(c, "wood", c2, scale=scale, axis=axis, contrast=0.2, seed=_seed(rng))


def _metal(rng, v=(0.55, 0.85)) -> Material:
    g = _u(rng, *v)
    return Material((g, g, g * 1.02), "noise", scale=0.02, contrast=0.15, seed=_seed(rng))


# ----------------------------------------------------------------------------------------------


def mug(rng) -> tuple[PartsBuilder, np.ndarray, dict]:
    b = PartsBuilder()
    H, Rb = _u(rng, 0.08, 0.12), _u(rng, 0.035, 0.05)
    Rt = Rb * _u(rng, 1.0, 1.15)
    wall = _u(rng, 0.004, 0.006)
    body_c = _rand_color(rng)
    band_c = _contrast_color(body_c, rng)
    zb = _u(rng, 0.15, 0.6) * H
    band = Decal(
        (-BIG, -BIG, zb),
        (BIG, BIG, zb + _u(rng, 0.08, 0.2) * H),
        band_c,
        str(rng.choice(["plain", "stripes", "checker"])),
        body_c,
        scale=0.006,
    )
    logo_z = _u(rng, 0.35, 0.65) * H
    logo = Decal(
        (0.5 * Rb, -0.5 * Rb, logo_z - 0.2 * H),
        (BIG, 0.5 * Rb, logo_z + 0.2 * H),
        _contrast_color(body_c, rng),
        str(rng.choice(["checker", "dots", "stripes"])),
        body_c,
        scale=0.008,
    )
    body = b.material(
        Material(
            body_c,
            str(rng.choice(["plain", "speckle", "noise"])),
            band_c,
            scale=0.015,
            contrast=0.25,
            seed=_seed(rng),
            decals=(band, logo),
        )
    )
    inner = b.material(
        Material(_hsv(0.1, _u(rng, 0, 0.2), _u(rng, 0.7, 0.95)), "noise", scale=0.01, contrast=0.25, seed=_seed(rng))
    )
    b.add(lathe([(0, 0), (Rb, 0), (Rt, H)], sections=40), body)
    b.add(lathe([(Rt, H), (Rt - wall, H), (Rb - wall, wall), (0, wall)], sections=40), inner)
    # handle in the y-z plane at +y (BACK): a superellipse from round (C) to square (D)
    square = _u(rng, 2.0, 6.0)
    reach, half = _u(rng, 0.025, 0.04), _u(rng, 0.28, 0.4) * H
    zc = _u(rng, 0.45, 0.55) * H
    th = np.linspace(-np.pi / 2, np.pi / 2, 25)
    c, s = np.cos(th), np.sin(th)
    y = Rb - wall / 2 + (Rt - Rb) * 0.5 + reach * np.sign(c) * np.abs(c) ** (2 / square)
    z = zc + half * np.sign(s) * np.abs(s) ** (2 / square)
    hr = _u(rng, 0.005, 0.008)
    b.add(
        tube(np.stack([np.zeros_like(y), y, z], 1), hr, sections=10, scale_xy=(1.0, _u(rng, 0.6, 1.0))),
        b.material(Material(body_c, "plain", contrast=0.25, seed=_seed(rng))),
    )
    return b, np.eye(3), {"height": H, "radius": Rb, "handle_reach": reach, "handle_squareness": square}


def chair(rng):
    b = PartsBuilder()
    w, d = _u(rng, 0.4, 0.55), _u(rng, 0.38, 0.5)
    hs, ts = _u(rng, 0.42, 0.5), _u(rng, 0.03, 0.08)
    hb = _u(rng, 0.3, 0.5)
    legs_style = str(rng.choice(["square", "round", "pedestal", "sled"]))
    back_style = str(rng.choice(["panel", "slats", "frame"]))
    arms = bool(rng.uniform() < 0.4)
    fab_c = _rand_color(rng)
    fabric = Material(
        fab_c,
        str(rng.choice(["checker", "stripes", "dots", "speckle"])),
        _contrast_color(fab_c, rng),
        scale=_u(rng, 0.02, 0.05),
        axis=(1.0, 0.0, 0.0),
        contrast=0.25,
        seed=_seed(rng),
    )
    seat = b.material(fabric)
    frame = b.material(_wood(rng, axis=(0.0, 0.0, 1.0)) if rng.uniform() < 0.6 else _metal(rng, (0.15, 0.6)))
    b.add(box((w, d, ts), (0, 0, hs - ts / 2)), seat)
    lw = _u(rng, 0.025, 0.045)
    corners = [(sx * (w / 2 - lw), sy * (d / 2 - lw)) for sx in (-1, 1) for sy in (-1, 1)]
    if legs_style == "square":
        for x, y in corners:
            b.add(box((lw, lw, hs - ts), (x, y, (hs - ts) / 2)), frame)
    elif legs_style == "round":
        splay = _u(rng, 0.0, 0.05)
        for x, y in corners:
            b.add(
                cylinder(lw / 2, (x + np.sign(x) * splay, y + np.sign(y) * splay, 0.0), (x, y, hs - ts), sections=12),
                frame,
            )
    elif legs_style == "pedestal":
        b.add(cylinder(lw * 0.8, (0, 0, 0.05), (0, 0, hs - ts), sections=16), frame)
        n_feet = int(rng.integers(4, 6))
        for k in range(n_feet):
            a = 2 * np.pi * k / n_feet
            r = 0.45 * min(w, d) + 0.05
            b.add(cylinder(lw * 0.5, (0, 0, 0.04), (r * np.cos(a), r * np.sin(a), 0.015), sections=10), frame)
            b.add(ellipsoid((0.02, 0.02, 0.015), (r * np.cos(a), r * np.sin(a), 0.015), subdivisions=1), frame)
    else:  # sled: two runners along y joined to the seat by posts
        for sx in (-1, 1):
            x = sx * (w / 2 - lw)
            b.add(box((lw, d, lw), (x, 0, lw / 2)), frame)
            for sy in (-1, 1):
                b.add(box((lw, lw, hs - ts), (x, sy * (d / 2 - lw), (hs - ts) / 2)), frame)
    # backrest at +y (user backward), tilted back by `tilt`
    tilt = _u(rng, 0.0, 15.0)
    Rt = rot("x", -tilt)
    base = np.array([0.0, d / 2 - lw / 2, hs])
    up = Rt @ np.array([0.0, 0.0, 1.0])
    back = b.material(fabric)
    if back_style == "panel":
        b.add(box((w, lw, hb), base + up * hb / 2, Rt), back)
    else:
        for sx in (-1, 1):
            b.add(box((lw, lw, hb), base + up * hb / 2 + np.array([sx * (w / 2 - lw / 2), 0, 0]), Rt), frame)
        b.add(box((w, lw, hb * 0.25), base + up * hb * 0.87, Rt), back)
        if back_style == "slats":
            n = int(rng.integers(2, 5))
            for k in range(n):
                x = (k + 1) / (n + 1) * (w - 2 * lw) - (w / 2 - lw)
                b.add(box((lw * 0.8, lw * 0.6, hb * 0.75), base + up * hb * 0.375 + np.array([x, 0, 0]), Rt), frame)
    if arms:
        ha = _u(rng, 0.18, 0.26)
        for sx in (-1, 1):
            x = sx * (w / 2 - lw / 2)
            b.add(box((lw * 1.5, d * 0.9, lw), (x, 0.0, hs + ha)), frame)
            b.add(box((lw, lw, ha), (x, -d / 2 + d * 0.1, hs + ha / 2)), frame)
    return (
        b,
        np.eye(3),
        {
            "width": w,
            "depth": d,
            "seat_height": hs,
            "back_height": hb,
            "legs": legs_style,
            "back": back_style,
            "armrests": arms,
        },
    )


def car_automobile(rng):
    b = PartsBuilder()
    kind = str(rng.choice(["sedan", "hatchback", "suv", "van"]))
    L = _u(rng, 3.6, 4.9)
    W = _u(rng, 1.65, 1.95)
    clear = _u(rng, 0.25, 0.4) if kind == "suv" else _u(rng, 0.14, 0.22)
    hbody = _u(rng, 0.55, 0.8)
    hcab = _u(rng, 0.42, 0.6) if kind != "van" else _u(rng, 0.6, 0.8)
    r_wheel = _u(rng, 0.29, 0.38) if kind != "suv" else _u(rng, 0.36, 0.42)
    paint_c = _rand_color(rng, s=(0.0, 0.9), v=(0.25, 0.95))
    paint = b.material(Material(paint_c, "noise", scale=0.3, contrast=0.12, seed=_seed(rng)))
    glass = b.material(Material(_hsv(0.6, 0.3, _u(rng, 0.08, 0.2)), "noise", scale=0.2, contrast=0.3, seed=_seed(rng)))
    tyre = b.material(Material((0.06, 0.06, 0.06), "noise", scale=0.05, contrast=0.35, seed=_seed(rng)))
    hub = b.material(_metal(rng))
    head = b.material(Material((0.97, 0.97, 0.92), "plain", contrast=0.05, seed=_seed(rng)))
    tail = b.material(Material((0.85, 0.05, 0.05), "plain", contrast=0.1, seed=_seed(rng)))
    trim = b.material(Material((0.12, 0.12, 0.13), "noise", scale=0.1, contrast=0.3, seed=_seed(rng)))
    plate = b.material(
        Material(
            (0.95, 0.95, 0.9),
            "stripes",
            (0.1, 0.1, 0.1),
            scale=0.04,
            axis=(1.0, 0.0, 0.0),
            contrast=0.05,
            seed=_seed(rng),
        )
    )
    z0 = clear + r_wheel * 0.3
    b.add(box((W, L, hbody), (0, 0, z0 + hbody / 2)), paint)
    # cabin: a trapezoid in (y, z) extruded along x; front (windscreen) toward -y
    frac = {"sedan": (0.42, 0.5), "hatchback": (0.5, 0.6), "suv": (0.55, 0.65), "van": (0.7, 0.8)}[kind]
    Lc = L * _u(rng, *frac)
    yc = {"sedan": 0.05, "hatchback": 0.14, "suv": 0.12, "van": 0.05}[kind] * L
    y0, y1 = yc - Lc / 2, min(yc + Lc / 2, L / 2)
    rake_f = _u(rng, 0.3, 0.5) * hcab * (0.5 if kind == "van" else 1.0) * 1.5
    rake_r = _u(rng, 0.1, 0.4) * hcab * (0.3 if kind in ("suv", "van", "hatchback") else 1.0)
    zc = z0 + hbody
    Wc = W * _u(rng, 0.84, 0.94)
    cab = [(y0, zc), (y1, zc), (y1 - rake_r, zc + hcab), (y0 + rake_f, zc + hcab)]
    b.add(prism(cab, Wc, axis="x"), glass)
    roof = [
        (y0 + rake_f - 0.03, zc + hcab - 0.02),
        (y1 - rake_r + 0.03, zc + hcab - 0.02),
        (y1 - rake_r, zc + hcab + 0.04),
        (y0 + rake_f, zc + hcab + 0.04),
    ]
    b.add(prism(roof, Wc * 1.02, axis="x"), paint)
    # pillars between windows (B pillar) in body colour
    b.add(box((Wc * 1.01, 0.08, hcab * 0.95), (0, (y0 + y1) / 2 + 0.1, zc + hcab * 0.48)), paint)
    over = _u(rng, 0.7, 0.95)
    wy = L / 2 - over
    tw = _u(rng, 0.18, 0.24)
    for sx in (-1, 1):
        for sy in (-1, 1):
            x_out = sx * (W / 2 + 0.01)
            b.add(cylinder(r_wheel, (x_out - sx * tw, sy * wy, r_wheel), (x_out, sy * wy, r_wheel), sections=20), tyre)
            b.add(
                cylinder(
                    r_wheel * 0.55,
                    (x_out - sx * 0.02, sy * wy, r_wheel),
                    (x_out + sx * 0.01, sy * wy, r_wheel),
                    sections=16,
                ),
                hub,
            )
    zl = z0 + hbody * _u(rng, 0.65, 0.8)
    lw, lh = W * _u(rng, 0.14, 0.22), hbody * _u(rng, 0.12, 0.22)
    for sx in (-1, 1):
        b.add(box((lw, 0.04, lh), (sx * (W / 2 - lw / 2 - 0.05), -L / 2 - 0.01, zl)), head)  # front = -y
        b.add(box((lw * 0.9, 0.04, lh), (sx * (W / 2 - lw / 2 - 0.05), L / 2 + 0.01, zl)), tail)  # rear = +y
    b.add(box((W * 0.4, 0.03, hbody * 0.22), (0, -L / 2 - 0.005, zl - lh * 0.2)), trim)  # grille
    for sy in (-1, 1):
        b.add(box((W * 1.01, 0.1, hbody * 0.2), (0, sy * (L / 2 - 0.02), z0 + hbody * 0.15)), trim)  # bumpers
    b.add(box((0.5, 0.02, 0.12), (0, L / 2 + 0.03, z0 + hbody * 0.42)), plate)
    return b, np.eye(3), {"kind": kind, "length": L, "width": W, "cabin_height": hcab, "wheel_radius": r_wheel}


def shoe(rng):
    b = PartsBuilder()
    L, W = _u(rng, 0.24, 0.31), _u(rng, 0.085, 0.11)
    ts = _u(rng, 0.018, 0.035)
    style = str(rng.choice(["low", "sneaker", "high"]))
    h_ankle = {"low": (0.05, 0.065), "sneaker": (0.07, 0.09), "high": (0.12, 0.15)}[style]
    ha = _u(rng, *h_ankle)
    upper_c = _rand_color(rng, s=(0.0, 0.8), v=(0.3, 0.95))
    sole_v = _u(rng, 0.05, 0.3)
    sole = b.material(
        Material(
            (sole_v, sole_v, sole_v * 0.95),
            "stripes",
            (sole_v * 0.5,) * 3,
            scale=0.006,
            axis=(0.0, 1.0, 0.0),
            contrast=0.25,
            seed=_seed(rng),
        )
    )
    # footprint: wider at the ball of the foot (front, -y), narrower heel (+y)
    t = np.linspace(0, 2 * np.pi, 28, endpoint=False)
    x = W / 2 * np.cos(t) * (1.0 - 0.18 * (np.sin(t) > 0) * np.sin(t))
    y = L / 2 * np.sin(t)
    b.add(prism(np.stack([x, y], 1), ts, axis="z", offset=ts / 2), sole)
    lace_c = (0.95, 0.95, 0.95) if rng.uniform() < 0.7 else _contrast_color(upper_c, rng)
    laces = Decal(
        (-0.018, -0.3 * L, ts + 0.02),
        (0.018, 0.08 * L, BIG),
        lace_c,
        "stripes",
        tuple(0.6 * c for c in upper_c),
        scale=0.012,
        axis=(0.0, 1.0, 0.0),
    )
    opening = Decal(
        (-0.3 * W, 0.12 * L, ts + ha * 0.85), (0.3 * W, 0.45 * L, BIG), (0.05, 0.04, 0.04), "noise", scale=0.01
    )
    side = Decal(
        (0.36 * W, -0.1 * L, ts + 0.015),
        (BIG, 0.25 * L, ts + 0.04),
        _contrast_color(upper_c, rng),
        "stripes",
        upper_c,
        scale=0.02,
        axis=(0.0, 1.0, 1.0),
    )
    side2 = Decal(
        (-BIG, -0.1 * L, ts + 0.015),
        (-0.36 * W, 0.25 * L, ts + 0.04),
        side.color,
        "stripes",
        upper_c,
        scale=0.02,
        axis=(0.0, 1.0, 1.0),
    )
    upper = b.material(
        Material(
            upper_c,
            str(rng.choice(["noise", "checker", "speckle"])),
            tuple(0.8 * c for c in upper_c),
            scale=0.008,
            contrast=0.25,
            seed=_seed(rng),
            decals=(laces, opening, side, side2),
        )
    )

    def dome(radii, center):
        m = ellipsoid(radii, center, subdivisions=3)
        v = m.vertices.copy()
        v[:, 2] = np.maximum(v[:, 2], ts * 0.9)  # flat bottom resting inside the sole
        m.vertices = v
        return m

    b.add(dome((W / 2 * 0.92, L / 2 * 0.88, _u(rng, 0.045, 0.06)), (0, -0.02 * L, ts)), upper)  # toe box / vamp
    b.add(dome((W / 2 * 0.88, L * 0.2, ha), (0, 0.26 * L, ts)), upper)  # ankle collar at the heel (+y)
    return b, np.eye(3), {"length": L, "width": W, "style": style, "ankle_height": ha}


def laptop_computer(rng):
    b = PartsBuilder()
    W, D = _u(rng, 0.3, 0.4), _u(rng, 0.2, 0.27)
    tb, tl = _u(rng, 0.012, 0.024), _u(rng, 0.005, 0.01)
    alpha = np.radians(_u(rng, 95.0, 130.0))
    shell_c = _hsv(rng.uniform(), _u(rng, 0.0, 0.3), _u(rng, 0.15, 0.85))
    key_c = tuple(0.25 * c for c in shell_c) if shell_c[0] > 0.4 else (0.05, 0.05, 0.05)
    keyboard = Decal(
        (-0.42 * W, -0.1 * D, tb - 0.001), (0.42 * W, 0.42 * D, BIG), key_c, "grid", shell_c, scale=W / 16.5
    )
    pad = Decal(
        (-0.13 * W, -0.46 * D, tb - 0.001),
        (0.13 * W, -0.16 * D, BIG),
        tuple(min(1, 1.15 * c + 0.05) for c in shell_c),
        "plain",
    )
    shell = b.material(Material(shell_c, "noise", scale=0.05, contrast=0.15, seed=_seed(rng), decals=(keyboard, pad)))
    b.add(box((W, D, tb), (0, 0, tb / 2)), shell)
    hinge = np.array([0.0, D / 2, tb])
    dirv = np.array([0.0, -np.cos(alpha), np.sin(alpha)])  # along the lid, away from the hinge
    n = np.array([0.0, -np.sin(alpha), -np.cos(alpha)])  # screen normal, toward the user
    R = np.stack([[1.0, 0.0, 0.0], dirv, n], axis=1)
    lid = b.material(Material(shell_c, "noise", scale=0.05, contrast=0.15, seed=_seed(rng)))
    b.add(box((W, D, tl), hinge + dirv * D / 2 - n * tl / 2, R), lid)
    wall_c = _rand_color(rng, v=(0.3, 0.8))
    screen = b.material(
        Material(
            wall_c,
            str(rng.choice(["noise", "stripes", "checker"])),
            tuple(0.3 * c for c in wall_c),
            scale=0.03,
            axis=(1.0, 0.0, 1.0),
            contrast=0.3,
            seed=_seed(rng),
        )
    )
    b.add(box((W * 0.9, D * 0.86, 0.001), hinge + dirv * D * 0.52 + n * 0.0004, R), screen)
    return b, np.eye(3), {"width": W, "depth": D, "open_angle_deg": float(np.degrees(alpha))}


def book(rng):
    b = PartsBuilder()
    w, t, h = _u(rng, 0.13, 0.21), _u(rng, 0.012, 0.06), _u(rng, 0.18, 0.28)
    tc = _u(rng, 0.0015, 0.003)
    cover_c = _rand_color(rng)
    title = Decal(
        (-w / 2 + 0.015, -BIG, 0.55 * h),
        (w / 2 - 0.01, -t / 2 + tc * 1.01, 0.8 * h),
        _contrast_color(cover_c, rng),
        str(rng.choice(["plain", "checker", "stripes"])),
        cover_c,
        scale=0.012,
    )
    art = Decal(
        (-w / 2 + 0.03, -BIG, 0.15 * h),
        (w / 2 - 0.02, -t / 2 + tc * 1.01, 0.48 * h),
        _rand_color(rng),
        "noise",
        scale=0.02,
    )
    barcode = Decal(
        (0.1 * w, t / 2 - tc * 1.01, -BIG),
        (0.4 * w, BIG, 0.12 * h),
        (0.95, 0.95, 0.95),
        "stripes",
        (0.05, 0.05, 0.05),
        scale=0.003,
        axis=(1.0, 0.0, 0.0),
    )
    spine_band = Decal((-BIG, -BIG, 0.75 * h), (-w / 2 + tc * 1.01, BIG, 0.85 * h), title.color, "plain")
    cover = b.material(
        Material(cover_c, "noise", scale=0.03, contrast=0.25, seed=_seed(rng), decals=(title, art, barcode, spine_band))
    )
    pages = b.material(
        Material(
            _hsv(0.12, _u(rng, 0.05, 0.2), _u(rng, 0.85, 0.97)),
            "stripes",
            (0.75, 0.73, 0.68),
            scale=0.0025,
            axis=(0.0, 1.0, 0.0),
            contrast=0.15,
            seed=_seed(rng),
        )
    )
    # covers in builder coordinates with the box from (-w/2, -t/2, 0) to (w/2, t/2, h)
    b.add(box((w, tc, h), (0, -t / 2 + tc / 2, h / 2)), cover)  # front cover (-y)
    b.add(box((w, tc, h), (0, t / 2 - tc / 2, h / 2)), cover)  # back cover (+y)
    b.add(box((tc, t, h), (-w / 2 + tc / 2, 0, h / 2)), cover)  # spine (-x)
    inset = 0.003
    b.add(box((w - tc - inset, t - 2 * tc, h - 2 * inset), (-w / 2 + tc + (w - tc - inset) / 2, 0, h / 2)), pages)
    lying = bool(rng.uniform() < 0.7)
    rest = rot("x", -90.0) if lying else np.eye(3)  # lying: BACK (+y) points down, front cover up
    return b, rest, {"width": w, "thickness": t, "height": h, "lying": lying}


def banana(rng):
    b = PartsBuilder()
    L, r0 = _u(rng, 0.15, 0.22), _u(rng, 0.015, 0.021)
    phim = np.radians(_u(rng, 25.0, 42.0))
    Rc = L / (2 * phim)
    phi = np.linspace(-phim, phim, 24)
    # arc in the y-z plane: middle at y = 0 (toward the user, -y side), ends bend toward +y
    P = np.stack([np.zeros_like(phi), Rc * (1 - np.cos(phi)), Rc * np.sin(phi)], 1)
    s = (phi + phim) / (2 * phim)
    r = r0 * np.maximum(np.sin(np.pi * np.clip(s, 0.03, 0.97)) ** 0.45, 0.25)
    ripe = _u(rng, 0.0, 1.0)
    peel_c = _hsv(_u(rng, 0.12, 0.17) - 0.03 * ripe, _u(rng, 0.7, 0.9), _u(rng, 0.75, 0.92))
    peel = b.material(
        Material(peel_c, "speckle", (0.35, 0.22, 0.08), scale=_u(rng, 0.008, 0.02), contrast=0.2, seed=_seed(rng))
    )
    b.add(tube(P, r, sections=7, scale_xy=(1.0, _u(rng, 0.85, 1.0))), peel)
    stem_c = b.material(Material((0.45, 0.42, 0.2), "noise", scale=0.005, contrast=0.3, seed=_seed(rng)))
    tdir = np.array([0.0, np.sin(phim), np.cos(phim)])  # tangent at the top end (+z)
    ls = _u(rng, 0.015, 0.03)
    b.add(cylinder(r0 * 0.28, P[-1] - tdir * 0.004, P[-1] + tdir * ls, sections=8), stem_c)
    tip = b.material(Material((0.12, 0.09, 0.05), "noise", scale=0.005, contrast=0.3, seed=_seed(rng)))
    b.add(ellipsoid((r0 * 0.3, r0 * 0.3, r0 * 0.3), P[0], subdivisions=1), tip)
    return b, rot("y", -90.0), {"length": L, "radius": r0, "bend_deg": float(np.degrees(2 * phim))}


def knife(rng):
    b = PartsBuilder()
    Lh, Lb = _u(rng, 0.09, 0.13), _u(rng, 0.1, 0.2)
    hb = _u(rng, 0.018, 0.045)
    tb = _u(rng, 0.0015, 0.0025)
    hx, hy = _u(rng, 0.014, 0.022), _u(rng, 0.018, 0.028)
    hb = max(hb, hy + _u(rng, 0.004, 0.012))  # the edge reaches below the handle, as on kitchen knives
    y_sp = hy / 2  # spine (+y, away from the object) aligned with the handle's back
    u = np.linspace(0, 1, 14)
    tip_shape = _u(rng, 2.0, 5.0)
    edge = [(y_sp - hb + hb * uu**tip_shape, Lb * uu) for uu in u[::-1]]  # from tip down to the bolster
    poly = [(y_sp, 0.0), (y_sp, Lb * 0.985)] + edge[:-1] + [(y_sp - hb, 0.0)]
    steel = b.material(
        Material(
            (0.78, 0.79, 0.8),
            "stripes",
            (0.68, 0.69, 0.71),
            scale=0.004,
            axis=(0.0, 0.0, 1.0),
            contrast=0.12,
            seed=_seed(rng),
        )
    )
    b.add(prism(poly, tb, axis="x"), steel)
    if rng.uniform() < 0.5:
        hm = _wood(rng, axis=(0.0, 0.0, 1.0), scale=0.004)
    else:
        c = _rand_color(rng, v=(0.1, 0.6))
        hm = Material(c, "noise", scale=0.01, contrast=0.3, seed=_seed(rng))
    handle = b.material(hm)
    b.add(prism(rounded_rect(hx, hy, min(hx, hy) * 0.45), Lh, axis="z", offset=-Lh / 2), handle)
    rivet = b.material(_metal(rng, (0.7, 0.9)))
    for k in range(int(rng.integers(2, 4))):
        z = -Lh * (0.2 + 0.3 * k)
        b.add(cylinder(0.0025, (-hx / 2 - 0.0005, 0, z), (hx / 2 + 0.0005, 0, z), sections=8), rivet)
    return b, rot("y", -90.0), {"handle_length": Lh, "blade_length": Lb, "blade_height": hb}


def suitcase(rng):
    b = PartsBuilder()
    W, D, H = _u(rng, 0.36, 0.5), _u(rng, 0.2, 0.3), _u(rng, 0.5, 0.75)
    rw = _u(rng, 0.022, 0.04)
    z0 = rw * 1.6
    body_c = _rand_color(rng, s=(0.0, 0.9))
    zipper = Decal(
        (-BIG, -0.006, -BIG),
        (BIG, 0.006, BIG),
        (0.08, 0.08, 0.08),
        "stripes",
        (0.5, 0.5, 0.5),
        scale=0.004,
        axis=(0.0, 0.0, 1.0),
    )
    hard = bool(rng.uniform() < 0.6)
    body = b.material(
        Material(
            body_c,
            "stripes" if hard else "checker",
            tuple(0.75 * c for c in body_c),
            scale=_u(rng, 0.03, 0.07),
            axis=(1.0, 0.0, 0.0),
            contrast=0.25,
            seed=_seed(rng),
            decals=(zipper,),
        )
    )
    b.add(prism(rounded_rect(W, D, _u(rng, 0.02, 0.08)), H, axis="z", offset=z0 + H / 2), body)
    dark = b.material(Material((0.08, 0.08, 0.09), "noise", scale=0.01, contrast=0.3, seed=_seed(rng)))
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (W / 2 - rw * 1.2), sy * (D / 2 - rw * 1.2)
            b.add(cylinder(rw, (x - 0.01, y, rw), (x + 0.01, y, rw), sections=14), dark)
            b.add(box((rw * 1.6, rw * 1.6, rw * 0.7), (x, y, z0 - rw * 0.35)), dark)
    hw = _u(rng, 0.1, 0.16)
    th = np.linspace(0, np.pi, 15)
    path = np.stack([-hw / 2 * np.cos(th), np.zeros_like(th), z0 + H - 0.005 + _u(rng, 0.025, 0.04) * np.sin(th)], 1)
    b.add(tube(path, 0.009, sections=8), dark)
    return b, np.eye(3), {"width": W, "depth": D, "height": H, "hard_shell": hard}


def spatula(rng):
    b = PartsBuilder()
    Lh, Ln = _u(rng, 0.12, 0.18), _u(rng, 0.03, 0.06)
    bw, bl = _u(rng, 0.06, 0.1), _u(rng, 0.07, 0.11)
    bt = _u(rng, 0.002, 0.004)
    rh = _u(rng, 0.008, 0.012)
    handle = b.material(
        _wood(rng, axis=(0.0, 0.0, 1.0), scale=0.004)
        if rng.uniform() < 0.5
        else Material(_rand_color(rng), "noise", scale=0.01, contrast=0.3, seed=_seed(rng))
    )
    b.add(
        lathe([(0, -Lh - Ln), (rh * 0.9, -Lh - Ln), (rh, -Ln - Lh * 0.3), (rh * 0.7, -Ln), (0, -Ln)], sections=16),
        handle,
    )
    blade_c = _hsv(rng.uniform(), _u(rng, 0.0, 0.8), _u(rng, 0.1, 0.8))
    slots = bool(rng.uniform() < 0.5)
    slot_dec = (
        (
            Decal(
                (-0.35 * bw, -BIG, 0.25 * bl),
                (0.35 * bw, BIG, 0.85 * bl),
                (0.03, 0.03, 0.03),
                "stripes",
                blade_c,
                scale=bw / 5,
                axis=(1.0, 0.0, 0.0),
            ),
        )
        if slots
        else ()
    )
    blade = b.material(Material(blade_c, "noise", scale=0.01, contrast=0.25, seed=_seed(rng), decals=slot_dec))
    b.add(box((0.012, bt * 1.5, Ln + 0.004), (0, 0, -Ln / 2)), blade)
    taper = _u(rng, 0.55, 0.9)
    poly = rounded_rect(bl, bw, _u(rng, 0.003, 0.02))  # (z, x) before the taper
    poly[:, 1] *= taper + (1 - taper) * (poly[:, 0] + bl / 2) / bl
    poly[:, 0] += bl / 2
    b.add(prism(poly, bt, axis="y"), blade)
    return b, rot("x", 90.0), {"handle_length": Lh, "blade_width": bw, "blade_length": bl, "slots": slots}


def chopping_board(rng):
    b = PartsBuilder()
    L, W, t = _u(rng, 0.3, 0.5), _u(rng, 0.2, 0.35), _u(rng, 0.015, 0.04)
    if rng.uniform() < 0.65:
        m = _wood(rng, axis=(1.0, 0.0, 0.0), scale=_u(rng, 0.006, 0.015))
        c2 = tuple(0.7 * c for c in m.color)
        m = replace(
            m,
            decals=(
                Decal(
                    (-BIG, -BIG, -BIG),
                    (-L / 2 + 0.03, BIG, BIG),
                    c2,
                    "wood",
                    m.color2,
                    scale=m.scale,
                    axis=(0.0, 1.0, 0.0),
                ),
                Decal(
                    (L / 2 - 0.03, -BIG, -BIG),
                    (BIG, BIG, BIG),
                    c2,
                    "wood",
                    m.color2,
                    scale=m.scale,
                    axis=(0.0, 1.0, 0.0),
                ),
            ),
        )
    else:
        m = Material(
            _hsv(rng.uniform(), _u(rng, 0.0, 0.6), _u(rng, 0.6, 0.95)),
            "speckle",
            (0.5, 0.5, 0.5),
            scale=0.01,
            contrast=0.2,
            seed=_seed(rng),
        )
    b.add(prism(rounded_rect(L, W, _u(rng, 0.005, 0.05)), t, axis="z"), b.material(m))
    return b, np.eye(3), {"length": L, "width": W, "thickness": t}


def bottle(rng):
    b = PartsBuilder()
    style = str(rng.choice(["wine", "water", "beer"]))
    H = {"wine": (0.28, 0.33), "water": (0.18, 0.26), "beer": (0.2, 0.25)}[style]
    H = _u(rng, *H)
    R = _u(rng, 0.03, 0.045)
    rn = _u(rng, 0.01, 0.016)
    hs = _u(rng, 0.5, 0.7) * H
    hcap = _u(rng, 0.015, 0.03)
    sh = (H - hcap - hs) * (0.35 if style == "wine" else 0.6)
    a = np.linspace(0, np.pi / 2, 8)
    shoulder = [(rn + (R - rn) * np.cos(x) ** (0.7 if style == "wine" else 1.5), hs + sh * np.sin(x)) for x in a]
    prof = [(0, 0), (R * 0.92, 0), (R, 0.008), (R, hs)] + shoulder[1:] + [(rn, H - hcap), (0, H - hcap)]
    glass_c = [(0.1, 0.35, 0.12), (0.35, 0.2, 0.07), (0.6, 0.7, 0.75), (0.15, 0.3, 0.6)][int(rng.integers(0, 4))]
    label_c = _rand_color(rng, v=(0.5, 0.95))
    l0 = _u(rng, 0.15, 0.3) * hs
    label = Decal(
        (-BIG, -BIG, l0),
        (BIG, BIG, l0 + _u(rng, 0.4, 0.7) * (hs - l0)),
        label_c,
        str(rng.choice(["checker", "stripes", "dots"])),
        _contrast_color(label_c, rng),
        scale=_u(rng, 0.008, 0.02),
    )
    glass = b.material(Material(glass_c, "noise", scale=0.02, contrast=0.25, seed=_seed(rng), decals=(label,)))
    b.add(lathe(prof, sections=36), glass)
    cap = b.material(
        Material(
            _rand_color(rng),
            "stripes",
            (0.2, 0.2, 0.2),
            scale=0.004,
            axis=(0.0, 0.0, 1.0),
            contrast=0.2,
            seed=_seed(rng),
        )
    )
    b.add(lathe([(0, H - hcap - 0.002), (rn * 1.15, H - hcap - 0.002), (rn * 1.15, H), (0, H)], sections=24), cap)
    return b, np.eye(3), {"style": style, "height": H, "radius": R}


def bowl(rng):
    b = PartsBuilder()
    R, H = _u(rng, 0.06, 0.14), _u(rng, 0.04, 0.09)
    rf, hf = _u(rng, 0.4, 0.55) * R, _u(rng, 0.005, 0.012)
    wall = _u(rng, 0.004, 0.008)
    p = _u(rng, 0.45, 1.0)
    z = np.linspace(hf, H, 12)
    r_out = rf + (R - rf) * ((z - hf) / (H - hf)) ** p
    outer_c = _rand_color(rng)
    rim = Decal((-BIG, -BIG, H - _u(rng, 0.005, 0.015)), (BIG, BIG, BIG), _contrast_color(outer_c, rng), "plain")
    outer = b.material(
        Material(
            outer_c,
            str(rng.choice(["speckle", "noise", "dots"])),
            _contrast_color(outer_c, rng),
            scale=0.012,
            contrast=0.25,
            seed=_seed(rng),
            decals=(rim,),
        )
    )
    inner = b.material(
        Material(
            _hsv(rng.uniform(), _u(rng, 0.0, 0.4), _u(rng, 0.6, 0.95)),
            "noise",
            scale=0.015,
            contrast=0.25,
            seed=_seed(rng),
        )
    )
    b.add(lathe([(0, 0), (rf, 0), (rf, hf)] + list(zip(r_out, z)), sections=40), outer)
    zi = np.linspace(hf + wall, H, 12)[::-1]
    ri = np.maximum(rf + (R - rf) * ((zi - hf) / (H - hf)) ** p - wall, 0.001)
    b.add(lathe([(R, H), (R - wall, H)] + list(zip(ri, zi))[1:] + [(0, hf + wall)], sections=40), inner)
    return b, np.eye(3), {"radius": R, "height": H, "profile_power": p}


def table(rng):
    b = PartsBuilder()
    style = str(rng.choice(["four_legs", "square", "round_pedestal", "round_legs"]))
    Ht = _u(rng, 0.45, 0.78)
    tt = _u(rng, 0.025, 0.05)
    top = b.material(_wood(rng, axis=(1.0, 0.0, 0.0), scale=0.03))
    leg = b.material(_wood(rng, axis=(0.0, 0.0, 1.0), scale=0.02) if rng.uniform() < 0.6 else _metal(rng, (0.1, 0.7)))
    lw = _u(rng, 0.04, 0.07)
    if style in ("four_legs", "square"):
        w = _u(rng, 0.8, 1.6) if style == "four_legs" else _u(rng, 0.6, 1.0)
        d = _u(rng, 0.6, 0.9) if style == "four_legs" else w
        b.add(box((w, d, tt), (0, 0, Ht - tt / 2)), top)
        inset = _u(rng, 0.03, 0.08)
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.add(
                    box(
                        (lw, lw, Ht - tt), (sx * (w / 2 - inset - lw / 2), sy * (d / 2 - inset - lw / 2), (Ht - tt) / 2)
                    ),
                    leg,
                )
        if rng.uniform() < 0.6:  # apron
            ha = _u(rng, 0.06, 0.12)
            for sy in (-1, 1):
                b.add(box((w - 2 * inset, 0.02, ha), (0, sy * (d / 2 - inset - lw / 2), Ht - tt - ha / 2)), leg)
            for sx in (-1, 1):
                b.add(box((0.02, d - 2 * inset, ha), (sx * (w / 2 - inset - lw / 2), 0, Ht - tt - ha / 2)), leg)
        size = (w, d)
    else:
        r = _u(rng, 0.35, 0.6)
        b.add(lathe([(0, Ht - tt), (r, Ht - tt), (r, Ht), (0, Ht)], sections=48), top)
        if style == "round_pedestal":
            b.add(cylinder(lw * 0.8, (0, 0, 0.02), (0, 0, Ht - tt), sections=20), leg)
            b.add(lathe([(0, 0), (r * 0.55, 0), (r * 0.5, 0.03), (lw, 0.06), (0, 0.06)], sections=32), leg)
        else:
            n = int(rng.integers(3, 5))
            for k in range(n):
                a = 2 * np.pi * k / n
                b.add(
                    cylinder(
                        lw / 2,
                        (0.8 * r * np.cos(a), 0.8 * r * np.sin(a), 0),
                        (0.6 * r * np.cos(a), 0.6 * r * np.sin(a), Ht - tt),
                        sections=12,
                    ),
                    leg,
                )
        size = (2 * r, 2 * r)
    return b, np.eye(3), {"style": style, "height": Ht, "top_size": size}


def apple(rng):
    b = PartsBuilder()
    R = _u(rng, 0.035, 0.05)
    squash, widen = _u(rng, 0.85, 1.05), _u(rng, 0.0, 0.12)
    dt, db = _u(rng, 0.12, 0.25), _u(rng, 0.05, 0.15)
    th = np.linspace(0, np.pi, 25)
    r = R * np.sin(th) * (1 + widen * (-np.cos(th)))
    z = -R * squash * np.cos(th) - dt * R * np.exp(-((np.pi - th) ** 2) / 0.12) + db * R * np.exp(-(th**2) / 0.12)
    r[0] = r[-1] = 0.0
    col = _hsv(_u(rng, -0.03, 0.28), _u(rng, 0.6, 0.9), _u(rng, 0.5, 0.85))
    blush = Decal((-BIG, -BIG, 0.2 * R), (BIG, BIG, BIG), tuple(0.8 * c for c in col), "noise", scale=0.02)
    skin = b.material(
        Material(
            col,
            "speckle",
            (0.9, 0.85, 0.45),
            scale=_u(rng, 0.006, 0.01),
            contrast=0.2,
            seed=_seed(rng),
            decals=(blush,),
        )
    )
    b.add(lathe(np.stack([r, z], 1), sections=32), skin)
    ls = _u(rng, 0.012, 0.025)
    bend = _u(rng, -0.006, 0.006)
    zt = z[-1]
    path = np.stack([np.linspace(0, bend, 6), np.zeros(6), zt - 0.003 + np.linspace(0, ls, 6)], 1)
    stem = b.material(Material((0.3, 0.2, 0.1), "noise", scale=0.004, contrast=0.3, seed=_seed(rng)))
    b.add(tube(path, 0.0022, sections=6), stem)
    return b, np.eye(3), {"radius": R, "squash": squash, "widen": widen}


def dumbbell(rng):
    b = PartsBuilder()
    Lg, rb = _u(rng, 0.1, 0.16), _u(rng, 0.012, 0.018)
    rw, tw = _u(rng, 0.04, 0.07), _u(rng, 0.03, 0.06)
    hexagonal = bool(rng.uniform() < 0.5)
    bar = b.material(
        Material((0.75, 0.75, 0.77), "grid", (0.45, 0.45, 0.47), scale=0.004, contrast=0.15, seed=_seed(rng))
    )
    b.add(cylinder(rb, (0, 0, -Lg / 2 - tw), (0, 0, Lg / 2 + tw), sections=16), bar)
    wc = _rand_color(rng, v=(0.1, 0.7)) if rng.uniform() < 0.6 else (0.07, 0.07, 0.07)
    weight = b.material(Material(wc, "noise", scale=0.015, contrast=0.3, seed=_seed(rng)))
    for s in (-1, 1):
        b.add(cylinder(rw, (0, 0, s * Lg / 2), (0, 0, s * (Lg / 2 + tw)), sections=6 if hexagonal else 28), weight)
    return b, rot("y", 90.0), {"grip_length": Lg, "weight_radius": rw, "weight_thickness": tw, "hexagonal": hexagonal}


def rolling_pin(rng):
    b = PartsBuilder()
    Lr, rr = _u(rng, 0.2, 0.3), _u(rng, 0.022, 0.035)
    wood = b.material(_wood(rng, axis=(1.0, 0.0, 0.0), scale=0.005))
    if rng.uniform() < 0.3:  # French pin: one tapered piece, no handles
        prof = [(0, -Lr / 2 - 0.05), (rr * 0.5, -Lr / 2 - 0.05), (rr, 0), (rr * 0.5, Lr / 2 + 0.05), (0, Lr / 2 + 0.05)]
        b.add(lathe(prof, sections=28, axis="x"), wood)
        return b, np.eye(3), {"roller_length": Lr + 0.1, "radius": rr, "handles": False}
    b.add(lathe([(0, -Lr / 2), (rr, -Lr / 2), (rr, Lr / 2), (0, Lr / 2)], sections=28, axis="x"), wood)
    lh, rh = _u(rng, 0.06, 0.1), _u(rng, 0.011, 0.016)
    hc = b.material(
        _wood(rng, axis=(1.0, 0.0, 0.0), scale=0.004)
        if rng.uniform() < 0.6
        else Material(_rand_color(rng), "noise", scale=0.01, contrast=0.3, seed=_seed(rng))
    )
    for s in (-1, 1):
        z0, z1 = s * Lr / 2, s * (Lr / 2 + lh)
        lo, hi = min(z0, z1), max(z0, z1)
        prof = [
            (0, lo),
            (rh * (0.7 if s > 0 else 1.2), lo),
            (rh, (lo + hi) / 2),
            (rh * (1.2 if s > 0 else 0.7), hi),
            (0, hi),
        ]
        b.add(lathe(prof, sections=20, axis="x"), hc)
    return b, np.eye(3), {"roller_length": Lr, "radius": rr, "handles": True, "handle_length": lh}


def ball(rng):
    b = PartsBuilder()
    R = _u(rng, 0.03, 0.12)
    style = str(rng.choice(["beach", "soccer", "basket", "plain"]))
    if style == "beach":
        m = Material(
            _rand_color(rng, v=(0.7, 0.95)),
            "stripes",
            _rand_color(rng, v=(0.7, 0.95)),
            scale=R * 0.9,
            axis=(0.6, 0.0, 0.8),
            contrast=0.15,
            seed=_seed(rng),
        )
    elif style == "soccer":
        m = Material((0.95, 0.95, 0.95), "dots", (0.05, 0.05, 0.05), scale=R * 0.7, contrast=0.15, seed=_seed(rng))
    elif style == "basket":
        m = Material((0.85, 0.4, 0.1), "grid", (0.05, 0.05, 0.05), scale=R * 0.95, contrast=0.25, seed=_seed(rng))
    else:
        m = Material(_rand_color(rng), "speckle", (0.95, 0.95, 0.95), scale=R * 0.3, contrast=0.2, seed=_seed(rng))
    b.add(ellipsoid((R, R, R), subdivisions=3), b.material(m))
    return b, np.eye(3), {"radius": R, "style": style}


FAMILIES: dict[str, Callable] = {
    "mug": mug,
    "chair": chair,
    "car automobile": car_automobile,
    "shoe": shoe,
    "laptop computer": laptop_computer,
    "book": book,
    "banana": banana,
    "knife": knife,
    "suitcase": suitcase,
    "spatula": spatula,
    "chopping board": chopping_board,
    "bottle": bottle,
    "bowl": bowl,
    "table": table,
    "apple": apple,
    "dumbbell": dumbbell,
    "rolling pin": rolling_pin,
    "ball": ball,
}
CATEGORIES: tuple[str, ...] = tuple(FAMILIES)


def make_object(category: str, rng: np.random.Generator) -> ObjectModel:
    """Sample one instance of `category` (a key of FAMILIES) in its canonical frame."""
    if category not in FAMILIES:
        raise InputError(f"synthetic world: unknown category {category!r}; expected one of {', '.join(CATEGORIES)}")
    builder, rest, params = FAMILIES[category](rng)
    mesh, fm, mats, _ = builder.build()
    ext = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
    grain = float(max(ext.max(), 1e-3) / 45.0)
    mats = [m if m.grain is not None else replace(m, grain=grain) for m in mats]
    return ObjectModel(category, mesh, fm, mats, np.asarray(rest, dtype=np.float64), params)
