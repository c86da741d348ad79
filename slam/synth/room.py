"""The procedural room: layout, class ids, textures, shading, camera and camera path.

World frame: z up, the floor at z = 0, the room centred on the z axis. Cameras use OpenCV axes.

A room holds ~30 objects of ~22 classes (bed, table, chairs, sofa, cabinet, lamps, books, cup, plant,
pillows, rug, picture, door, window, tv-screen, ...), each built from boxes, capped cylinders and
ellipsoids with plausible sizes. Every part has a solid texture evaluated in its own local frame
(so it sticks to the surface from every view) and is shaded Lambertian with fixed lights, which is
view-independent like the SLAM map. The seed jitters positions, yaw, colours and texture phases.

Class ids: each object kind lists its Replica name first and then synonyms (e.g. sofa: sofa, couch;
tv-screen: tv-screen, tv, monitor). With a class list, an object takes the id of the first of its
names the list contains (names compared with `treegen.classlist.normalize_name`: case, `-`, `_` and
spaces do not matter); objects with no matching name are left out of the room; wall, floor and
ceiling without a match are labelled 0 (void).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam.render.camera import Camera
from slam.synth import raycast
from treegen.classlist import load_class_list, normalize_name
from treegen.resources import classes_dir

log = logging.getLogger("slam.synth")

ROOM_SIZE = (6.0, 5.0, 2.7)  # x, y, z extent in metres
HORIZONTAL_FOV_DEG = 80.0
STEP_M = 0.02  # camera travel per frame
AMBIENT = 0.35
# (direction towards the light, intensity): a key light from above and a weaker fill light.
DIRECTIONAL_LIGHTS = (((0.35, 0.25, 1.0), 0.45), ((-0.6, -0.5, 0.35), 0.2))
POINT_LIGHT = ((0.4, -0.3, 2.5), 0.45)  # position, intensity (ceiling lamp: soft gradients on walls)

# Class names of each object kind: the Replica name first, then synonyms used by other lists.
CLASS_NAMES: dict[str, tuple[str, ...]] = {
    "wall": ("wall",),
    "floor": ("floor",),
    "ceiling": ("ceiling",),
    "rug": ("rug", "carpet", "mat"),
    "table": ("table", "dining table", "coffee table", "desk"),
    "chair": ("chair", "office chair", "armchair"),
    "cup": ("cup", "mug"),
    "book": ("book", "books"),
    "vase": ("vase", "bottle"),
    "bed": ("bed",),
    "blanket": ("blanket", "comforter"),
    "pillow": ("pillow", "cushion"),
    "nightstand": ("nightstand", "cabinet"),
    "lamp": ("lamp",),
    "picture": ("picture", "painting", "poster"),
    "door": ("door",),
    "bin": ("bin", "trash can", "basket"),
    "sofa": ("sofa", "couch"),
    "cushion": ("cushion", "pillow"),
    "clock": ("clock",),
    "window": ("window",),
    "tv-stand": ("tv-stand", "tv stand", "cabinet"),
    "tv-screen": ("tv-screen", "tv", "monitor"),
    "cabinet": ("cabinet", "wardrobe", "dresser"),
    "shelf": ("shelf", "bookshelf"),
    "indoor-plant": ("indoor-plant", "plant", "potted plant"),
    "exercise-ball": ("exercise-ball", "exercise ball", "ball"),
}
STRUCTURE = ("wall", "floor", "ceiling")


@dataclass(frozen=True)
class Texture:
    """A solid pattern blending two colours: 'noise' (value noise), 'stripes' or 'grid'."""

    kind: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale: float  # pattern period in metres
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)  # stripes: across this local direction
    phase: tuple[float, float, float] = (0.0, 0.0, 0.0)  # offset in metres (seed-dependent)


@dataclass(frozen=True)
class Part:
    shape: str  # "box", "cylinder", "ellipsoid"
    center: tuple[float, float, float]
    size: tuple[
        float, float, float
    ]  # box: full extents; cylinder: (diameter, diameter, height); ellipsoid: axes
    texture: Texture
    rotation: tuple[tuple[float, ...], ...] = (
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
    )  # local->world


@dataclass(frozen=True)
class SceneObject:
    name: str  # instance, e.g. "chair_2"
    kind: str  # key of CLASS_NAMES
    class_id: int
    class_name: str  # as spelled in the class list
    parts: tuple[Part, ...]


@dataclass(frozen=True)
class Room:
    size: tuple[float, float, float]
    structure: dict[str, tuple[int, str, Texture]]  # wall/floor/ceiling -> (class id, class name, texture)
    objects: tuple[SceneObject, ...]
    dropped: tuple[str, ...] = ()  # object kinds left out: no matching class in the class list
    # Flattened over all parts of all objects, for the ray caster (derived in __post_init__).
    primitives: raycast.Primitives = field(init=False, repr=False, compare=False)
    part_class_ids: np.ndarray = field(init=False, repr=False, compare=False)  # [P] int64
    # Surfaces = the parts, then floor, ceiling, wall.
    textures: TextureTable = field(init=False, repr=False, compare=False)
    surface_class_ids: np.ndarray = field(init=False, repr=False, compare=False)  # [P + 3] int64

    def __post_init__(self) -> None:
        parts = [part for obj in self.objects for part in obj.parts]
        primitives = raycast.Primitives(
            shapes=np.array([raycast.SHAPE_NAMES[p.shape] for p in parts], dtype=np.int64),
            centers=np.array([p.center for p in parts], dtype=np.float64).reshape(-1, 3),
            rotations=np.array([p.rotation for p in parts], dtype=np.float64).reshape(-1, 3, 3),
            sizes=np.array([p.size for p in parts], dtype=np.float64).reshape(-1, 3) / 2.0,
        )
        class_ids = np.array([obj.class_id for obj in self.objects for _ in obj.parts], dtype=np.int64)
        structure = [self.structure[kind] for kind in ("floor", "ceiling", "wall")]
        object.__setattr__(self, "primitives", primitives)
        object.__setattr__(self, "part_class_ids", class_ids)
        object.__setattr__(
            self, "textures", TextureTable([p.texture for p in parts] + [t for _, _, t in structure])
        )
        surface_ids = np.concatenate([class_ids, np.array([cid for cid, _, _ in structure], dtype=np.int64)])
        object.__setattr__(self, "surface_class_ids", surface_ids)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:  # ([3] min corner, [3] max corner)
        sx, sy, sz = self.size
        return np.array([-sx / 2, -sy / 2, 0.0]), np.array([sx / 2, sy / 2, sz])


# --------------------------------------------------------------------------------------------- classes
def resolve_classes(class_list: Path | None) -> tuple[dict[str, tuple[int, str]], list[str]]:
    """Object kind -> (class id, class name) from a class list (the shipped Replica list by default),
    and the kinds with no matching name."""
    leaves = load_class_list(class_list if class_list is not None else classes_dir() / "replica.txt")
    by_name = {normalize_name(leaf.name): (leaf.id, leaf.name) for leaf in leaves}
    resolved: dict[str, tuple[int, str]] = {}
    unmatched = []
    for kind, names in CLASS_NAMES.items():
        match = next((by_name[normalize_name(n)] for n in names if normalize_name(n) in by_name), None)
        if match is None:
            unmatched.append(kind)
        else:
            resolved[kind] = match
    return resolved, unmatched


# ---------------------------------------------------------------------------------------------- layout
def _rot_z(yaw: float) -> tuple[tuple[float, ...], ...]:
    c, s = math.cos(yaw), math.sin(yaw)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


_AXIS_Y = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))  # local z -> world y (a disc on a y wall)


class _Designer:
    """Draws the seed-dependent jitter: colours, texture phases and small displacements."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def texture(self, kind: str, a: tuple[float, ...], b: tuple[float, ...], scale: float) -> Texture:
        tint = self.rng.uniform(-0.06, 0.06, size=3)
        direction = self.rng.normal(size=3)
        direction[np.argmax(np.abs(direction))] *= 3.0  # mostly along one axis, never parallel to a face
        return Texture(
            kind=kind,
            color_a=tuple(float(v) for v in np.clip(np.asarray(a) + tint, 0.02, 0.98)),
            color_b=tuple(float(v) for v in np.clip(np.asarray(b) + tint, 0.02, 0.98)),
            scale=float(scale * self.rng.uniform(0.85, 1.15)),
            direction=tuple(float(v) for v in direction / np.linalg.norm(direction)),
            phase=tuple(float(v) for v in self.rng.uniform(0.0, 10.0, size=3)),
        )

    def jitter(self, amount: float) -> np.ndarray:  # [2] horizontal displacement
        return self.rng.uniform(-amount, amount, size=2)

    def angle(self, amount: float) -> float:
        return float(self.rng.uniform(-amount, amount))


def _box(center: tuple, size: tuple, texture: Texture, yaw: float = 0.0) -> Part:
    return Part("box", tuple(map(float, center)), tuple(map(float, size)), texture, _rot_z(yaw))


def _cylinder(
    center: tuple, radius: float, height: float, texture: Texture, rotation: tuple | None = None
) -> Part:
    rot = rotation if rotation is not None else _rot_z(0.0)
    return Part("cylinder", tuple(map(float, center)), (2 * radius, 2 * radius, float(height)), texture, rot)


def _ellipsoid(center: tuple, axes: tuple, texture: Texture) -> Part:
    return Part("ellipsoid", tuple(map(float, center)), tuple(2.0 * float(a) for a in axes), texture)


def _shift(part: Part, dx: float, dy: float) -> Part:
    x, y, z = part.center
    return Part(part.shape, (x + dx, y + dy, z), part.size, part.texture, part.rotation)


def _furniture(d: _Designer) -> list[tuple[str, str, list[Part]]]:
    """(instance name, kind, parts) of every object, in metres (room: x in [-3, 3], y in [-2.5, 2.5])."""
    objects: list[tuple[str, str, list[Part]]] = []

    def add(name: str, kind: str, *parts: Part) -> None:
        objects.append((name, kind, list(parts)))

    tex = d.texture
    wood = tex("stripes", (0.60, 0.42, 0.25), (0.43, 0.29, 0.16), 0.08)
    # Middle of the room: rug, table with a cup, a book and a vase, two chairs.
    add(
        "rug",
        "rug",
        _box((0, 0, 0.005), (2.2, 1.6, 0.01), tex("grid", (0.62, 0.16, 0.16), (0.86, 0.70, 0.42), 0.25)),
    )
    legs = [_box((sx * 0.55, sy * 0.35, 0.36), (0.05, 0.05, 0.72), wood) for sx in (-1, 1) for sy in (-1, 1)]
    add("table", "table", _box((0, 0, 0.74), (1.2, 0.8, 0.04), wood), *legs)
    for i, side in enumerate((-1, 1), start=1):
        fabric = tex("noise", (0.25, 0.35, 0.58), (0.12, 0.18, 0.34), 0.12)
        x = side * 0.85
        seat = _box((x, 0, 0.45), (0.45, 0.45, 0.05), fabric)
        back = _box((x + side * 0.2, 0, 0.725), (0.05, 0.45, 0.5), fabric)
        chair_legs = [
            _box((x + ox * 0.2, oy * 0.2, 0.2125), (0.04, 0.04, 0.425), wood)
            for ox in (-1, 1)
            for oy in (-1, 1)
        ]
        add(f"chair_{i}", "chair", seat, back, *chair_legs)
    cx, cy = d.jitter(0.08)
    add(
        "cup",
        "cup",
        _cylinder(
            (0.25 + cx, 0.15 + cy, 0.81),
            0.04,
            0.10,
            tex("stripes", (0.92, 0.92, 0.86), (0.20, 0.50, 0.80), 0.04),
        ),
    )
    bx, by = d.jitter(0.08)
    book_cover = tex("stripes", (0.72, 0.10, 0.10), (0.95, 0.90, 0.80), 0.05)
    add("book", "book", _box((-0.25 + bx, -0.12 + by, 0.78), (0.22, 0.16, 0.04), book_cover, d.angle(0.6)))
    add(
        "vase",
        "vase",
        _cylinder(
            (-0.05, 0.22, 0.885), 0.06, 0.25, tex("noise", (0.20, 0.56, 0.50), (0.08, 0.28, 0.28), 0.05)
        ),
    )

    # North-east: bed with blanket and pillows, nightstand with a lamp, picture, door, bin.
    bed_wood = tex("stripes", (0.42, 0.27, 0.15), (0.30, 0.18, 0.10), 0.10)
    mattress = tex("grid", (0.86, 0.84, 0.92), (0.52, 0.56, 0.80), 0.3)
    add(
        "bed",
        "bed",
        _box((1.9, 1.8, 0.15), (2.0, 1.4, 0.3), bed_wood),
        _box((1.9, 1.8, 0.40), (1.95, 1.35, 0.2), mattress),
        _box((2.9, 1.8, 0.45), (0.1, 1.4, 0.9), bed_wood),
    )
    add(
        "blanket",
        "blanket",
        _box(
            (1.35, 1.8, 0.515),
            (1.2, 1.42, 0.03),
            tex("stripes", (0.30, 0.55, 0.45), (0.85, 0.85, 0.70), 0.12),
        ),
    )
    for i, y in enumerate((1.45, 2.15), start=1):
        add(
            f"pillow_{i}",
            "pillow",
            _ellipsoid(
                (2.6, y, 0.56), (0.15, 0.28, 0.07), tex("noise", (0.95, 0.95, 0.90), (0.78, 0.72, 0.62), 0.08)
            ),
        )
    add(
        "nightstand",
        "nightstand",
        _box(
            (0.5, 2.27, 0.275),
            (0.5, 0.45, 0.55),
            tex("stripes", (0.50, 0.35, 0.20), (0.34, 0.22, 0.12), 0.07),
        ),
    )
    metal = tex("noise", (0.30, 0.30, 0.33), (0.52, 0.52, 0.55), 0.05)
    shade = tex("stripes", (0.95, 0.86, 0.60), (0.78, 0.64, 0.40), 0.05)
    add(
        "lamp_1",
        "lamp",
        _cylinder((0.5, 2.27, 0.565), 0.08, 0.03, metal),
        _cylinder((0.5, 2.27, 0.73), 0.012, 0.30, metal),
        _cylinder((0.5, 2.27, 0.93), 0.13, 0.20, shade),
    )
    add(
        "picture",
        "picture",
        _box(
            (2.985, 1.8, 1.5), (0.02, 0.8, 0.55), tex("noise", (0.18, 0.38, 0.72), (0.92, 0.72, 0.20), 0.10)
        ),
    )
    add(
        "door",
        "door",
        _box(
            (2.98, -1.2, 1.025),
            (0.04, 0.9, 2.05),
            tex("stripes", (0.66, 0.50, 0.35), (0.45, 0.32, 0.20), 0.12),
        ),
    )
    add(
        "bin",
        "bin",
        _cylinder((2.6, 0.4, 0.18), 0.15, 0.36, tex("stripes", (0.30, 0.30, 0.30), (0.56, 0.56, 0.56), 0.03)),
    )

    # South wall: sofa with cushions, a clock above it.
    sofa = tex("grid", (0.36, 0.46, 0.36), (0.20, 0.30, 0.22), 0.2)
    add(
        "sofa",
        "sofa",
        _box((0, -2.025, 0.21), (2.2, 0.85, 0.42), sofa),
        _box((0, -2.35, 0.645), (2.2, 0.2, 0.45), sofa),
        _box((-1.0, -2.025, 0.52), (0.2, 0.85, 0.2), sofa),
        _box((1.0, -2.025, 0.52), (0.2, 0.85, 0.2), sofa),
    )
    for i, x in enumerate((-0.45, 0.45), start=1):
        add(
            f"cushion_{i}",
            "cushion",
            _ellipsoid(
                (x, -2.17, 0.64), (0.22, 0.07, 0.2), tex("grid", (0.92, 0.62, 0.20), (0.70, 0.30, 0.10), 0.1)
            ),
        )
    add(
        "clock",
        "clock",
        _cylinder(
            (0, -2.48, 1.75), 0.17, 0.04, tex("grid", (0.95, 0.95, 0.95), (0.10, 0.10, 0.10), 0.05), _AXIS_Y
        ),
    )

    # West wall: window, tv on its stand; north-west: cabinet and a shelf of books.
    add(
        "window",
        "window",
        _box((-2.98, 1.1, 1.5), (0.04, 1.2, 1.0), tex("noise", (0.70, 0.85, 0.95), (0.95, 0.97, 1.00), 0.3)),
    )
    add(
        "tv-stand",
        "tv-stand",
        _box(
            (-2.775, 0, 0.25), (0.45, 1.6, 0.5), tex("stripes", (0.20, 0.20, 0.22), (0.42, 0.42, 0.44), 0.10)
        ),
    )
    screen = tex("noise", (0.05, 0.05, 0.08), (0.22, 0.27, 0.38), 0.15)
    add(
        "tv-screen",
        "tv-screen",
        _box((-2.85, 0, 0.95), (0.06, 1.1, 0.65), screen),
        _box((-2.85, 0, 0.56), (0.1, 0.3, 0.12), screen),
    )
    add(
        "cabinet",
        "cabinet",
        _box((-2.5, 2.27, 0.9), (0.9, 0.45, 1.8), tex("grid", (0.90, 0.88, 0.82), (0.68, 0.66, 0.58), 0.3)),
    )
    add(
        "shelf",
        "shelf",
        _box(
            (-1.0, 2.38, 1.4), (1.2, 0.24, 0.03), tex("stripes", (0.55, 0.40, 0.25), (0.40, 0.28, 0.16), 0.06)
        ),
    )
    for i, (x, w, h) in enumerate(
        ((-1.5, 0.05, 0.24), (-1.43, 0.04, 0.22), (-1.36, 0.06, 0.28), (-1.28, 0.05, 0.2)), 1
    ):
        cover = tex("stripes", tuple(d.rng.uniform(0.1, 0.9, 3)), (0.93, 0.90, 0.82), 0.04)
        add(f"shelf_book_{i}", "book", _box((x, 2.38, 1.415 + h / 2), (w, 0.18, h), cover))

    # Corners and free floor: a plant, a floor lamp, an exercise ball.
    px, py = d.jitter(0.05)
    pot = tex("stripes", (0.70, 0.36, 0.20), (0.50, 0.25, 0.12), 0.05)
    leaves = tex("noise", (0.14, 0.45, 0.14), (0.32, 0.66, 0.20), 0.06)
    add(
        "plant",
        "indoor-plant",
        _cylinder((2.55 + px, -2.1 + py, 0.175), 0.18, 0.35, pot),
        _ellipsoid((2.55 + px, -2.1 + py, 0.75), (0.35, 0.35, 0.45), leaves),
    )
    add(
        "lamp_2",
        "lamp",
        _cylinder((-2.55, -2.05, 0.015), 0.16, 0.03, metal),
        _cylinder((-2.55, -2.05, 0.73), 0.015, 1.40, metal),
        _cylinder((-2.55, -2.05, 1.55), 0.22, 0.30, shade),
    )
    ex, ey = d.jitter(0.1)
    ball = tex("stripes", (0.20, 0.30, 0.80), (0.90, 0.90, 0.95), 0.15)
    add("exercise-ball", "exercise-ball", _ellipsoid((2.2 + ex, -0.3 + ey, 0.3), (0.3, 0.3, 0.3), ball))
    return objects


def build_room(seed: int = 0, class_list: Path | None = None) -> Room:
    classes, unmatched = resolve_classes(class_list)
    designer = _Designer(seed)
    structure_textures = {
        "wall": designer.texture("noise", (0.84, 0.81, 0.74), (0.60, 0.58, 0.52), 0.35),
        "floor": designer.texture("stripes", (0.56, 0.39, 0.22), (0.37, 0.25, 0.14), 0.18),
        "ceiling": designer.texture("noise", (0.92, 0.92, 0.90), (0.74, 0.74, 0.71), 0.5),
    }
    structure = {}
    for kind, texture in structure_textures.items():
        class_id, name = classes.get(kind, (0, "void"))
        structure[kind] = (class_id, name, texture)
    objects = []
    dropped = set()
    for instance, kind, parts in _furniture(designer):
        if kind not in classes:
            dropped.add(kind)
            continue
        class_id, name = classes[kind]
        objects.append(SceneObject(instance, kind, class_id, name, tuple(parts)))
    for kind in (k for k in unmatched if k in STRUCTURE):
        log.warning("no class named like %r in the class list: it is labelled 0 (void)", kind)
    if dropped:
        log.warning("no class in the class list for %s: left out of the room", ", ".join(sorted(dropped)))
    return Room(size=ROOM_SIZE, structure=structure, objects=tuple(objects), dropped=tuple(sorted(dropped)))


# ------------------------------------------------------------------------------------ textures, shading
_NOISE_PERIOD = 64  # lattice cells before the noise repeats (textures are shifted by their own offsets)
_NOISE_TABLE = np.random.default_rng(20240611).random(_NOISE_PERIOD**3)  # fixed: the same for every seed


def value_noise(points: np.ndarray) -> np.ndarray:  # [M, 3] lattice units -> [M] smooth noise in [0, 1]
    """Trilinearly interpolated lattice noise with smoothstep weights (C1 across cells)."""
    cell = np.floor(points)
    frac = points - cell
    w = frac * frac * (3.0 - 2.0 * frac)
    i = cell.astype(np.int64) % _NOISE_PERIOD
    j = (i + 1) % _NOISE_PERIOD
    n = _NOISE_PERIOD
    out = np.zeros(len(points))
    for x_idx, wx in ((i[:, 0], 1.0 - w[:, 0]), (j[:, 0], w[:, 0])):
        for y_idx, wy in ((i[:, 1], 1.0 - w[:, 1]), (j[:, 1], w[:, 1])):
            base = (x_idx * n + y_idx) * n
            out += (
                wx
                * wy
                * ((1.0 - w[:, 2]) * _NOISE_TABLE[base + i[:, 2]] + w[:, 2] * _NOISE_TABLE[base + j[:, 2]])
            )
    return out


_KINDS = ("stripes", "grid", "noise")


class TextureTable:
    """The textures of many surfaces as arrays, so one frame's colours take a few array operations."""

    def __init__(self, textures: list[Texture]) -> None:
        unknown = sorted({t.kind for t in textures} - set(_KINDS))
        if unknown:
            raise ValueError(f"unknown texture kinds {unknown}; known: {_KINDS}")
        self.kind = np.array([_KINDS.index(t.kind) for t in textures], dtype=np.int64)
        self.color_a = np.array([t.color_a for t in textures], dtype=np.float64)
        self.color_b = np.array([t.color_b for t in textures], dtype=np.float64)
        self.scale = np.array([t.scale for t in textures], dtype=np.float64)
        self.direction = np.array([t.direction for t in textures], dtype=np.float64)
        self.phase = np.array([t.phase for t in textures], dtype=np.float64)

    def albedo(self, surface: np.ndarray, local: np.ndarray) -> np.ndarray:  # [M] ids, [M, 3] -> [M, 3]
        p = (local + self.phase[surface]) / self.scale[surface][:, None]  # in pattern periods
        kind = self.kind[surface]
        mix = np.empty(len(surface))
        stripes, grid, noise = (kind == k for k in range(3))
        mix[stripes] = 0.5 + 0.5 * np.sin(
            2.0 * math.pi * np.sum(p[stripes] * self.direction[surface[stripes]], 1)
        )
        mix[grid] = 0.5 + 0.5 * np.tanh(1.5 * np.sin(2.0 * math.pi * p[grid]).sum(axis=1))
        blotches = 0.65 * value_noise(2.0 * p[noise]) + 0.35 * value_noise(5.0 * p[noise] + 17.3)
        mix[noise] = np.clip((blotches - 0.5) * 1.6 + 0.5, 0.0, 1.0)
        # A fine noise on every surface: gradients for photometric tracking even inside flat stripes.
        mix = 0.85 * mix + 0.15 * value_noise(9.0 * p + 31.7)
        a, b = self.color_a[surface], self.color_b[surface]
        return a + (b - a) * mix[:, None]


def shading(points: np.ndarray, normals: np.ndarray) -> np.ndarray:  # [M, 3], [M, 3] -> [M] irradiance
    light = np.full(len(points), AMBIENT)
    for direction, intensity in DIRECTIONAL_LIGHTS:
        unit = np.asarray(direction) / np.linalg.norm(direction)
        light += intensity * np.maximum(normals @ unit, 0.0)
    position, intensity = POINT_LIGHT
    to_light = np.asarray(position) - points
    distance = np.linalg.norm(to_light, axis=1)
    cosine = np.maximum(np.sum(normals * to_light, axis=1) / np.maximum(distance, 1e-9), 0.0)
    light += intensity * cosine / (1.0 + (distance / 2.5) ** 2)
    return light


def render_view(room: Room, c2w: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(colour [H, W, 3] float in [0, 1], depth [H, W] metres, class ids [H, W] int64) seen from `c2w`."""
    room_min, room_max = room.bounds
    hits = raycast.cast(c2w, camera, room.primitives, room_min, room_max)
    # Surfaces: the parts in order, then floor, ceiling and wall (see Room.__post_init__).
    face = -1 - hits.primitive
    structure = np.where(face // 2 == 2, np.where(face % 2 == 0, 0, 1), 2)  # z-min floor, z-max ceiling
    surface = np.where(hits.primitive >= 0, hits.primitive, len(room.part_class_ids) + structure)
    colour = room.textures.albedo(surface, hits.local)
    points = c2w[:3, 3] + hits.t[:, None] * raycast.camera_rays(c2w, camera).reshape(-1, 3)
    colour *= shading(points, hits.normal)[:, None]
    shape = (camera.height, camera.width)
    labels = room.surface_class_ids[surface]
    return np.clip(colour, 0.0, 1.0).reshape(*shape, 3), hits.t.reshape(shape), labels.reshape(shape)


# ------------------------------------------------------------------------------------ camera and path
def synth_camera(width: int, height: int) -> Camera:
    """Square pixels, the principal point at the image centre, an 80 degree horizontal field of view."""
    focal = (width / 2.0) / math.tan(math.radians(HORIZONTAL_FOV_DEG) / 2.0)
    return Camera(fx=focal, fy=focal, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:  # [3], [3] -> [4, 4] c2w, OpenCV axes
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, position
    return pose


def camera_path(frames: int, seed: int = 0) -> np.ndarray:  # -> [frames, 4, 4] camera-to-world
    """A smooth walk on an ellipse around the table, 2 cm per frame, looking at the room centre.

    Height and target drift slowly (periods of ~80-140 frames), so the views differ in pitch and
    parallax without any jerk; the ellipse keeps clear of the furniture.
    """
    rng = np.random.default_rng(seed + 1_000_003)
    semi_x, semi_y = 1.7, 0.9
    theta = np.linspace(0.0, 2.0 * math.pi, 4097)
    ring = np.stack([semi_x * np.cos(theta), semi_y * np.sin(theta)], axis=1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ring, axis=0), axis=1))])
    start = rng.uniform(0.0, arc[-1])
    s = np.mod(start + STEP_M * np.arange(frames), arc[-1])
    angle = np.interp(s, arc, theta)
    k = np.arange(frames, dtype=np.float64)
    phases = rng.uniform(0.0, 2.0 * math.pi, size=4)
    height = 1.35 + 0.08 * np.sin(2.0 * math.pi * k / 140.0 + phases[0])
    positions = np.stack([semi_x * np.cos(angle), semi_y * np.sin(angle), height], axis=1)
    targets = np.stack(
        [
            0.25 * np.sin(2.0 * math.pi * k / 110.0 + phases[1]),
            0.15 * np.sin(2.0 * math.pi * k / 90.0 + phases[2]),
            0.90 + 0.10 * np.sin(2.0 * math.pi * k / 80.0 + phases[3]),
        ],
        axis=1,
    )
    return np.stack([look_at(p, t) for p, t in zip(positions, targets, strict=True)])


PATHS = ("orbit", "loop")
LOOP_CENTER = (0.0, -1.0)  # over the free floor between the table and the sofa
LOOP_MAX_RADIUS_M = 0.45  # keeps the circle over that free floor (table edge y = -0.4, sofa front -1.6)
LOOP_LOOK_M = 2.0  # horizontal distance to the look-at targets


def loop_radius(frames: int) -> float:
    """The loop's radius: STEP_M of travel per frame, capped so the circle stays over free floor."""
    return min(LOOP_MAX_RADIUS_M, frames * STEP_M / (2.0 * math.pi))


def loop_path(frames: int, seed: int = 0) -> np.ndarray:  # -> [frames, 4, 4] camera-to-world
    """One lap of a small circle beside the table, looking outwards, so the view pans once round the room.

    Frame k sits at angle phi_k = phi_0 + 2 pi k / frames and looks outwards along phi_k, at targets
    LOOP_LOOK_M away whose height (pitch) varies; the camera height varies too. Every modulation is
    periodic in phi, so the pose after the last one is the first again: the last frame is one step
    from the first and sees the same wall and furniture after the camera has seen the rest of the room
    (a loop closure). Travel is STEP_M per frame up to ~140 frames (less beyond, the radius is capped)
    and the view turns 360 / frames degrees per frame (3 at 120 frames).
    """
    rng = np.random.default_rng(seed + 2_000_003)
    phi = rng.uniform(0.0, 2.0 * math.pi) + 2.0 * math.pi * np.arange(frames) / frames
    phases = rng.uniform(0.0, 2.0 * math.pi, size=2)
    outward = np.stack([np.cos(phi), np.sin(phi), np.zeros(frames)], axis=1)
    height = 1.35 + 0.05 * np.sin(2.0 * phi + phases[0])
    positions = np.array([*LOOP_CENTER, 0.0]) + loop_radius(frames) * outward
    positions[:, 2] = height
    targets = positions + LOOP_LOOK_M * outward
    targets[:, 2] = 0.95 + 0.15 * np.sin(3.0 * phi + phases[1])
    return np.stack([look_at(p, t) for p, t in zip(positions, targets, strict=True)])


def camera_poses(path: str, frames: int, seed: int = 0) -> np.ndarray:  # -> [frames, 4, 4] camera-to-world
    """The poses of the named path: "orbit" (`camera_path`) or "loop" (`loop_path`)."""
    return {"orbit": camera_path, "loop": loop_path}[path](frames, seed)


def path_step(path: str, frames: int) -> float:
    """Nominal camera travel per frame of the named path, in metres (recorded in scene.json)."""
    return STEP_M if path == "orbit" else 2.0 * math.pi * loop_radius(frames) / frames
