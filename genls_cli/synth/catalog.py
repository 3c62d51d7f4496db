"""What synthetic scenes are made of: a vocabulary of objects, their parts, groups, and a layout.

Object names are "<colour> <noun>" ("red mug"), part names "<noun> <part>" ("mug handle",
"plant pot"; with the colour in front when two objects of the noun with parts are in the scene),
group names fixed phrases ("tea set"). Names are distinct within each level, and a name on two
levels always means the same pixels (an object without parts is also its own s entity).
Everything is built in an object's own frame (origin on the table under its centre, z up) and
then turned and moved into place.

Kinds with named parts: mug (body, handle), teapot (body, lid, spout, handle), lamp (base, pole,
shade), bottle (body, neck, cap), potted plant (pot, leaves). Kinds without: ball, cup, book,
block, vase, bowl, soda can, apple. Groups: tea set (teapot + cups), book stack (books piled up),
fruit bowl (a bowl with apples in it), toy blocks (blocks, one stacked).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from genls_cli.synth.presets import Preset
from genls_cli.synth.primitives import Box, Frustum, Ground, Shape, Sphere, horizontal_reach, top
from genls_cli.synth.raycast import Group, Lighting, Part, SceneObject, SynthScene
from genls_cli.synth.textures import Texture, random_waves

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.80, 0.16, 0.13),
    "orange": (0.92, 0.52, 0.14),
    "yellow": (0.92, 0.80, 0.22),
    "green": (0.24, 0.62, 0.26),
    "teal": (0.12, 0.56, 0.56),
    "blue": (0.20, 0.36, 0.82),
    "purple": (0.52, 0.28, 0.72),
    "pink": (0.94, 0.55, 0.68),
    "white": (0.90, 0.90, 0.87),
    "grey": (0.52, 0.52, 0.54),
    "brown": (0.52, 0.33, 0.18),
}
ALL_COLORS = tuple(COLORS)

Shaped = list[tuple[Shape, Texture]]
PartList = list[tuple[str | None, Shaped]]  # (part label or None for a partless object, shapes)


# ---------------------------------------------------------------------------- surfaces


def surface(rng: np.random.Generator, color: str, patterns=("stripes", "checker", "noise", "plain")) -> Texture:
    """A random smooth texture whose dominant colour is ``color``."""
    rgb = np.array(COLORS[color])
    pattern = str(rng.choice(patterns))
    style = rng.integers(3)
    if style == 0:
        other = 0.45 * rgb  # darker shade
    elif style == 1:
        other = rgb + 0.55 * (1.0 - rgb)  # lighter tint
    else:
        other = np.array(COLORS[str(rng.choice([c for c in ALL_COLORS if c != color]))])
    period = rng.uniform(0.12, 0.2)
    amount = rng.uniform(0.35, 0.6) if pattern != "plain" else rng.uniform(0.15, 0.3)
    return Texture(
        pattern,
        rgb,
        other,
        amount=amount,
        period=period,
        sharpness=rng.uniform(1.5, 3.0),
        phase=rng.uniform(0, 2 * math.pi),
        waves=random_waves(rng, 2.0 * period),
    )


def plain(rng: np.random.Generator, rgb) -> Texture:
    rgb = np.asarray(rgb, np.float64)
    return Texture("plain", rgb, 0.8 * rgb, amount=0.2, period=0.2, waves=random_waves(rng, 0.3))


# ---------------------------------------------------------------------------- kinds


def _ball(rng, color):
    r = rng.uniform(0.08, 0.12)
    return [(None, [(Sphere((0, 0, r), r), surface(rng, color))])]


def _cup(rng, color):
    r, h = rng.uniform(0.055, 0.07), rng.uniform(0.08, 0.11)
    return [(None, [(Frustum((0, 0, 0), h, 0.8 * r, r), surface(rng, color))])]


def _mug(rng, color):
    r, h = rng.uniform(0.075, 0.095), rng.uniform(0.15, 0.2)
    body = surface(rng, color)
    handle = Box((r + 0.02, 0.0, 0.55 * h), (0.035, 0.016, 0.3 * h))
    return [("body", [(Frustum((0, 0, 0), h, r, r), body)]), ("handle", [(handle, plain(rng, body.color))])]


def _teapot(rng, color):
    R = rng.uniform(0.11, 0.14)
    zc = 0.85 * R
    body = surface(rng, color)
    lid_tex = plain(rng, body.color + 0.35 * (1 - body.color))
    lid_z = zc + 0.8 * R
    lid = [
        (Frustum((0, 0, lid_z), 0.3 * R, 0.5 * R, 0.4 * R), lid_tex),
        (Sphere((0, 0, lid_z + 0.38 * R), 0.14 * R), lid_tex),
    ]
    spout = [(Box((1.05 * R, 0, zc + 0.1 * R), (0.38 * R, 0.1 * R, 0.1 * R)), plain(rng, body.color))]
    handle = [(Box((-1.02 * R, 0, zc + 0.1 * R), (0.22 * R, 0.07 * R, 0.32 * R)), plain(rng, 0.6 * body.color))]
    return [("body", [(Sphere((0, 0, zc), R), body)]), ("lid", lid), ("spout", spout), ("handle", handle)]


def _book(rng, color):
    half = (rng.uniform(0.07, 0.09), rng.uniform(0.05, 0.065), rng.uniform(0.013, 0.02))
    tex = surface(rng, color, patterns=("stripes", "plain", "noise"))
    return [(None, [(Box((0, 0, half[2]), half), tex)])]


def _block(rng, color):
    a = rng.uniform(0.04, 0.055)
    return [(None, [(Box((0, 0, a), (a, a, a)), surface(rng, color))])]


def _lamp(rng, color):
    body = surface(rng, color, patterns=("stripes", "noise", "plain"))
    pole_h = rng.uniform(0.22, 0.28)
    base = Frustum((0, 0, 0), 0.03, 0.1, 0.085)
    pole = Frustum((0, 0, 0.03), pole_h, 0.02, 0.02)
    shade = Frustum((0, 0, 0.03 + pole_h - 0.06), 0.12, rng.uniform(0.12, 0.14), 0.07)
    return [
        ("base", [(base, plain(rng, body.color))]),
        ("pole", [(pole, plain(rng, COLORS["grey"]))]),
        ("shade", [(shade, body)]),
    ]


def _vase(rng, color):
    h = rng.uniform(0.2, 0.28)
    return [(None, [(Frustum((0, 0, 0), h, rng.uniform(0.05, 0.06), rng.uniform(0.08, 0.1)), surface(rng, color))])]


def _bowl(rng, color):
    h = rng.uniform(0.06, 0.08)
    return [(None, [(Frustum((0, 0, 0), h, 0.07, rng.uniform(0.12, 0.14)), surface(rng, color))])]


def _bottle(rng, color):
    r, hb = rng.uniform(0.045, 0.055), rng.uniform(0.14, 0.18)
    body = surface(rng, color, patterns=("stripes", "noise", "plain"))
    neck = Frustum((0, 0, hb), 0.07, r, 0.4 * r)
    cap_color = COLORS[str(rng.choice(["white", "grey", "red", "blue"]))]
    cap = Frustum((0, 0, hb + 0.065), 0.035, 0.45 * r, 0.45 * r)
    return [
        ("body", [(Frustum((0, 0, 0), hb, r, r), body)]),
        ("neck", [(neck, plain(rng, body.color))]),
        ("cap", [(cap, plain(rng, cap_color))]),
    ]


def _plant(rng, color):
    h = rng.uniform(0.09, 0.11)
    r_top = rng.uniform(0.085, 0.095)
    leaves_r = rng.uniform(0.1, 0.12)
    green = np.array(COLORS["green"]) * rng.uniform(0.7, 1.0)
    leaves = Texture("noise", green, 0.6 * green, amount=0.6, period=0.12, sharpness=2.0, waves=random_waves(rng, 0.15))
    return [
        ("pot", [(Frustum((0, 0, 0), h, 0.07, r_top), surface(rng, color))]),
        ("leaves", [(Sphere((0, 0, h + 0.8 * leaves_r), leaves_r), leaves)]),
    ]


def _can(rng, color):
    r, h = rng.uniform(0.04, 0.048), rng.uniform(0.11, 0.13)
    return [(None, [(Frustum((0, 0, 0), h, r, r), surface(rng, color, patterns=("stripes", "noise")))])]


def _apple(rng, color):
    r = rng.uniform(0.045, 0.055)
    return [(None, [(Sphere((0, 0, 0.9 * r), r), surface(rng, color, patterns=("noise", "plain")))])]


@dataclass(frozen=True)
class Kind:
    noun: str
    build: Callable[[np.random.Generator, str], PartList]
    palette: tuple[str, ...] = ALL_COLORS
    parts: bool = False
    part_noun: str = ""  # first word(s) of part names; the noun when empty

    @property
    def part_prefix(self) -> str:
        return self.part_noun or self.noun


KINDS: dict[str, Kind] = {
    "ball": Kind("ball", _ball),
    "cup": Kind("cup", _cup),
    "mug": Kind("mug", _mug, parts=True),
    "teapot": Kind("teapot", _teapot, parts=True),
    "book": Kind("book", _book),
    "block": Kind("block", _block),
    "lamp": Kind("lamp", _lamp, parts=True),
    "vase": Kind("vase", _vase),
    "bowl": Kind("bowl", _bowl),
    "bottle": Kind("bottle", _bottle, ("green", "blue", "brown", "teal", "white", "red"), parts=True),
    "plant": Kind(
        "potted plant",
        _plant,
        ("red", "orange", "brown", "white", "blue", "grey", "teal"),
        parts=True,
        part_noun="plant",
    ),
    "can": Kind("soda can", _can),
    "apple": Kind("apple", _apple, ("red", "green", "yellow")),
}


# ---------------------------------------------------------------------------- pieces and groups


@dataclass
class Piece:
    """One object before it is placed: kind, colour and parts in a local frame."""

    kind: str
    color: str
    parts: PartList

    def moved(self, offset, yaw: float = 0.0) -> Piece:
        parts = [
            (label, [(s.moved(offset, yaw), t.moved(offset, yaw)) for s, t in shapes]) for label, shapes in self.parts
        ]
        return Piece(self.kind, self.color, parts)

    def shapes(self) -> list[Shape]:
        return [s for _, shapes in self.parts for s, _ in shapes]

    def reach(self) -> float:
        return max(horizontal_reach(s) for s in self.shapes())

    def top(self) -> float:
        return max(top(s) for s in self.shapes())


class ColorPicker:
    """Colours for new objects: never the same colour twice for one noun, new colours first."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.used: set[str] = set()
        self.used_by_kind: set[tuple[str, str]] = set()

    def piece(self, kind: str) -> Piece:
        spec = KINDS[kind]
        free = [c for c in spec.palette if (kind, c) not in self.used_by_kind]
        fresh = [c for c in free if c not in self.used] or free
        color = str(self.rng.choice(fresh))
        self.used.add(color)
        self.used_by_kind.add((kind, color))
        return Piece(kind, color, spec.build(self.rng, color))


def _tea_set(rng, pick: ColorPicker, count: int) -> list[Piece]:
    pot = pick.piece("teapot")
    pieces = [pot]
    start = rng.uniform(0, 2 * math.pi)
    for i in range(count - 1):
        cup = pick.piece("cup")
        angle = start + i * rng.uniform(1.3, 1.8)
        dist = pot.reach() + cup.reach() + rng.uniform(0.03, 0.06)
        pieces.append(cup.moved((dist * math.cos(angle), dist * math.sin(angle), 0.0), rng.uniform(0, 2 * math.pi)))
    return pieces


def _book_stack(rng, pick: ColorPicker, count: int) -> list[Piece]:
    pieces, z = [], 0.0
    for _ in range(count):
        book = pick.piece("book")
        offset = (rng.uniform(-0.015, 0.015), rng.uniform(-0.015, 0.015), z)
        pieces.append(book.moved(offset, rng.uniform(-0.4, 0.4)))
        z = pieces[-1].top()
    return pieces


def _fruit_bowl(rng, pick: ColorPicker, count: int) -> list[Piece]:
    bowl = pick.piece("bowl")
    rim = bowl.top()
    pieces = [bowl]
    apples = count - 1
    start = rng.uniform(0, 2 * math.pi)
    for i in range(apples):
        apple = pick.piece("apple")
        r = apple.parts[0][1][0][0].radius
        ring = 0.0 if apples == 1 else 1.2 * r / math.sin(math.pi / apples) if apples > 2 else 1.05 * r
        angle = start + 2 * math.pi * i / max(apples, 1)
        offset = (ring * math.cos(angle), ring * math.sin(angle), rim - 0.5 * r)
        pieces.append(apple.moved(offset, rng.uniform(0, 2 * math.pi)))
    return pieces


def _toy_blocks(rng, pick: ColorPicker, count: int) -> list[Piece]:
    first = pick.piece("block")
    pieces = [first]
    a = first.top() / 2.0
    for i in range(1, count):
        block = pick.piece("block")
        b = block.top() / 2.0
        if i == 1:
            offset = (a + b + rng.uniform(0.01, 0.03), rng.uniform(-0.02, 0.02), 0.0)
        else:  # stacked on the first block
            offset = (rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 2.0 * a)
        pieces.append(block.moved(offset, rng.uniform(-0.5, 0.5)))
    return pieces


@dataclass(frozen=True)
class GroupKind:
    name: str
    build: Callable[[np.random.Generator, ColorPicker, int], list[Piece]]
    kinds: tuple[str, ...]  # kinds it uses
    sizes: tuple[int, int]  # fewest and most members


GROUPS: dict[str, GroupKind] = {
    "tea set": GroupKind("tea set", _tea_set, ("teapot", "cup"), (2, 3)),
    "book stack": GroupKind("book stack", _book_stack, ("book",), (2, 3)),
    "fruit bowl": GroupKind("fruit bowl", _fruit_bowl, ("bowl", "apple"), (2, 4)),
    "toy blocks": GroupKind("toy blocks", _toy_blocks, ("block",), (2, 3)),
}


# ---------------------------------------------------------------------------- scenes


@dataclass
class Layout:
    scene: SynthScene
    place_radius: float  # objects stand inside this radius around the origin
    target: np.ndarray  # where the cameras look


def build_scene(preset: Preset, seed: int) -> Layout:
    """The objects, groups, table and light of a preset's scene for ``seed``."""
    rng = np.random.default_rng([seed, 0])
    pick = ColorPicker(rng)

    group_names = [str(g) for g in rng.choice(sorted(GROUPS), size=preset.groups, replace=False)]
    budget = preset.objects - 1  # keep at least one object outside the groups
    sizes = []
    for i, name in enumerate(group_names):
        lo, hi = GROUPS[name].sizes
        room = budget - sum(sizes) - lo * (len(group_names) - i - 1)
        sizes.append(int(rng.integers(lo, max(lo, min(hi, room)) + 1)))
    units: list[tuple[str | None, list[Piece]]] = []
    for name, size in zip(group_names, sizes):
        units.append((name, GROUPS[name].build(rng, pick, size)))

    used_kinds = {k for name in group_names for k in GROUPS[name].kinds}
    has_parts = any(KINDS[p.kind].parts for _, pieces in units for p in pieces)
    singles = [k for k in sorted(KINDS) if k not in used_kinds]
    n_single = preset.objects - sum(sizes)
    chosen = []
    if not has_parts:
        chosen.append(str(rng.choice([k for k in singles if KINDS[k].parts])))
    rest = [k for k in singles if k not in chosen]
    chosen += [str(k) for k in rng.choice(rest, size=n_single - len(chosen), replace=False)]
    for kind in chosen:
        units.append((None, [pick.piece(kind)]))

    place_radius = 0.45 + 0.06 * preset.objects
    placed, place_radius = _place(rng, units, place_radius)
    scene = _assemble(rng, placed, place_radius)
    return Layout(scene, place_radius, np.array([0.0, 0.0, 0.1]))


def _place(rng, units, radius) -> tuple[list[tuple[str | None, list[Piece]]], float]:
    """Non-overlapping positions and turns for the units (groups or single objects) in a disc."""
    order = sorted(range(len(units)), key=lambda i: -max(p.reach() for p in units[i][1]))
    for _ in range(50):
        spots: list[tuple[np.ndarray, float]] = []
        ok = True
        for i in order:
            reach = max(p.reach() for p in units[i][1])
            free = max(radius - reach, 0.0)
            for _ in range(300):
                rho, phi = free * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
                xy = np.array([rho * math.cos(phi), rho * math.sin(phi)])
                if all(np.linalg.norm(xy - q) >= reach + rq + 0.05 for q, rq in spots):
                    spots.append((xy, reach))
                    break
            else:
                ok = False
                break
        if ok:
            placed: list = [None] * len(units)
            for i, (xy, _) in zip(order, spots):
                yaw = rng.uniform(0, 2 * math.pi)
                name, pieces = units[i]
                placed[i] = (name, [p.moved((xy[0], xy[1], 0.0), yaw) for p in pieces])
            return placed, radius
        radius *= 1.08
    raise RuntimeError("could not lay the scene out")  # pragma: no cover - the disc grows until it fits


def _assemble(rng, placed, place_radius: float) -> SynthScene:
    pieces = [p for _, ps in placed for p in ps]
    nouns_with_parts = [KINDS[p.kind].noun for p in pieces if KINDS[p.kind].parts]
    objects, groups = [], []
    for group_name, ps in placed:
        members = []
        for p in ps:
            spec = KINDS[p.kind]
            name = f"{p.color} {spec.noun}"
            prefix = spec.part_prefix if nouns_with_parts.count(spec.noun) <= 1 else f"{p.color} {spec.part_prefix}"
            parts = [Part(f"{prefix} {label}" if spec.parts else name, shapes) for label, shapes in p.parts]
            objects.append(SceneObject(name, parts, has_parts=spec.parts, kind=p.kind, color=p.color))
            members.append(name)
        if group_name is not None:
            groups.append(Group(group_name, members))
    half_x = place_radius + rng.uniform(0.45, 0.65)
    half_y = place_radius + rng.uniform(0.3, 0.45)
    if rng.random() < 0.6:
        light_wood = np.array([0.78, 0.6, 0.4]) * rng.uniform(0.85, 1.0)
        ground_tex = Texture(
            "wood",
            light_wood,
            0.7 * light_wood,
            amount=rng.uniform(0.35, 0.55),
            period=rng.uniform(0.14, 0.22),
            phase=rng.uniform(0, 2 * math.pi),
            waves=random_waves(rng, 0.5),
        )
    else:
        cloth = np.array(COLORS[str(rng.choice(["red", "blue", "green", "teal", "grey"]))])
        ground_tex = Texture(
            "cloth",
            np.array([0.86, 0.85, 0.8]),
            cloth,
            amount=rng.uniform(0.4, 0.6),
            period=rng.uniform(0.3, 0.45),
            sharpness=rng.uniform(2.0, 3.0),
            phase=rng.uniform(0, 2 * math.pi),
        )
    azimuth = rng.uniform(0, 2 * math.pi)
    elevation = math.radians(rng.uniform(45, 65))
    light = Lighting(
        np.array(
            [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
        )
    )
    return SynthScene(objects, groups, Ground(half_x, half_y), ground_tex, (0.0, 0.0, 0.0), light)
