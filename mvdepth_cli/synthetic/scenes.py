"""Random analytic scenes: furnished rooms and open scenes with distant structure (numpy, seeded).

World frame: z up, metres. A Scene is a table of surfaces; surfaces 0..n_env-1 are the environment
(6 faces of the room box seen from inside: -x, +x, -y, +y walls, floor, ceiling; or one ground
plane z = 0), the rest are closed objects (boxes, capped cylinders, spheres) in local frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mvdepth_cli.synthetic.textures import TextureBank

KIND_ROOM, KIND_GROUND, KIND_BOX, KIND_CYL, KIND_SPHERE = 0, 1, 2, 3, 4
GLOSSY_SURFACES = 0.5  # the share of surfaces `add_gloss` makes glossy in a "glossy" sample (training, benchmarks)


@dataclass
class Scene:
    """Surface tables (S rows) and lighting. h_s3: half extents (cylinder: r, r, half height; sphere: r, r, r)."""

    kind_s: list[int] = field(default_factory=list)
    R_s33: list[np.ndarray] = field(default_factory=list)  # world_R_local
    c_s3: list[np.ndarray] = field(default_factory=list)
    h_s3: list[np.ndarray] = field(default_factory=list)
    tex_s: list[int] = field(default_factory=list)
    scale_s: list[float] = field(default_factory=list)  # metres per texture tile
    uv_angle_s: list[float] = field(default_factory=list)
    uv_off_s2: list[np.ndarray] = field(default_factory=list)
    tint_s3: list[np.ndarray] = field(default_factory=list)
    n_env: int = 0
    light_dir_3: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    ambient: float = 0.4
    diffuse: float = 0.6
    lamp_3: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lamp_power: float = 0.0
    light_rgb_3: np.ndarray = field(default_factory=lambda: np.ones(3))
    sky_rgb_3: np.ndarray = field(default_factory=lambda: np.array([0.6, 0.7, 0.9]))
    room_lo_3: np.ndarray | None = None  # room interior bounds (None for open scenes)
    room_hi_3: np.ndarray | None = None
    targets: list[np.ndarray] = field(default_factory=list)  # points worth looking at
    # View-dependent gloss (none unless a generator adds it: `add_gloss`): per surface the specular
    # reflectance (0 = matte) and the sharpness of its lobe, and the environment it reflects as
    # von Mises-Fisher lobes at infinity (unit world directions, amplitudes): windows, ceiling lights
    spec_s: np.ndarray | None = None
    sharp_s: np.ndarray | None = None
    env_dir_j3: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    env_amp_j: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def add(self, kind: int, R: np.ndarray, c: np.ndarray, h: np.ndarray, material: tuple) -> None:
        tex, scale, angle, off, tint = material
        self.kind_s.append(kind)
        self.R_s33.append(np.asarray(R, np.float64))
        self.c_s3.append(np.asarray(c, np.float64))
        self.h_s3.append(np.asarray(h, np.float64))
        self.tex_s.append(tex)
        self.scale_s.append(scale)
        self.uv_angle_s.append(angle)
        self.uv_off_s2.append(off)
        self.tint_s3.append(tint)

    def finish(self) -> None:
        """Turn the row lists into arrays."""
        for name in ("kind_s", "R_s33", "c_s3", "h_s3", "tex_s", "scale_s", "uv_angle_s", "uv_off_s2", "tint_s3"):
            setattr(self, name, np.asarray(getattr(self, name)))

    def inside_object(self, p_3: np.ndarray, margin: float) -> bool:
        """True when p lies within `margin` of an object's bounding box."""
        for s in range(self.n_env, len(self.kind_s)):
            q = self.R_s33[s].T @ (p_3 - self.c_s3[s])
            if np.all(np.abs(q) <= self.h_s3[s] + margin):
                return True
        return False


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis_angle(axis_3: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation by `angle` (rad) about unit `axis_3`."""
    k = np.asarray(axis_3, np.float64) / np.linalg.norm(axis_3)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def material(rng: np.random.Generator, bank: TextureBank, weights: dict[str, float], scale_m: tuple[float, float]) -> tuple:
    """(texture id, metres per tile, uv angle, uv offset, tint) drawn from category weights."""
    cats = list(weights)
    p = np.array([weights[c] for c in cats], np.float64)
    cat = cats[int(rng.choice(len(cats), p=p / p.sum()))]
    tex = int(rng.choice(bank.ids[cat]))
    scale = float(np.exp(rng.uniform(np.log(scale_m[0]), np.log(scale_m[1]))))
    angle = float(rng.choice([0.0, np.pi / 2])) if rng.random() < 0.6 else float(rng.uniform(0, 2 * np.pi))
    tint = np.clip(rng.normal(1.0, 0.12, 3), 0.6, 1.3) * rng.uniform(0.5, 1.15)
    return tex, scale, angle, rng.uniform(0, 2, 2), tint


WALL_MAT = {"flat": 4, "lowtex": 4, "noise": 1, "stripes": 0.5, "photo": 1, "gradient": 0.5, "checkers": 0.3}
FLOOR_MAT = {"lowtex": 2, "noise": 2, "stripes": 1, "checkers": 1, "photo": 3, "flat": 1}
OBJ_MAT = {"flat": 2, "lowtex": 2, "noise": 2, "stripes": 1.5, "checkers": 1, "gradient": 1, "text": 1, "photo": 3}


def _add_table(scene: Scene, rng: np.random.Generator, bank: TextureBank, xy: np.ndarray, yaw: float) -> None:
    """A table: a thin top on four thin legs (boxes or cylinders)."""
    w, d, height = rng.uniform(0.5, 1.8), rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.1)
    R = rot_z(yaw)
    top_t = rng.uniform(0.02, 0.06)
    scene.add(KIND_BOX, R, [xy[0], xy[1], height - top_t / 2], [w / 2, d / 2, top_t / 2], material(rng, bank, OBJ_MAT, (0.3, 2)))
    leg = rng.uniform(0.015, 0.04)
    kind = KIND_CYL if rng.random() < 0.5 else KIND_BOX
    mat = material(rng, bank, OBJ_MAT, (0.2, 1))
    for sx in (-1, 1):
        for sy in (-1, 1):
            off = R @ np.array([sx * (w / 2 - 2 * leg), sy * (d / 2 - 2 * leg), 0.0])
            scene.add(kind, R, [xy[0] + off[0], xy[1] + off[1], (height - top_t) / 2], [leg, leg, (height - top_t) / 2], mat)
    scene.targets.append(np.array([xy[0], xy[1], height]))


def room_scene(rng: np.random.Generator, bank: TextureBank) -> Scene:
    """A 3-8 m room with furniture-like boxes, tables, poles, cylinders, spheres and slanted boards."""
    L = np.array([rng.uniform(3, 8), rng.uniform(3, 8), rng.uniform(2.4, 3.5)])
    scene = Scene(room_lo_3=np.zeros(3), room_hi_3=L)
    env = [WALL_MAT] * 4 + [FLOOR_MAT, WALL_MAT]
    wall_mat = material(rng, bank, WALL_MAT, (1, 6))
    for face, weights in enumerate(env):
        same = face < 4 and rng.random() < 0.5
        scene.add(KIND_ROOM, np.eye(3), L / 2, L / 2, wall_mat if same else material(rng, bank, weights, (0.5, 6)))
    scene.n_env = 6
    _add_cabinets(scene, rng, bank, L)
    for _ in range(int(rng.integers(0, 3))):
        _add_table(scene, rng, bank, _floor_xy(rng, L, 0.8), rng.uniform(0, np.pi))
    _add_round_things(scene, rng, bank, L)
    _add_boards(scene, rng, bank, L)
    for _ in range(3):
        scene.targets.append(rng.uniform([0, 0, 0.3], L - [0, 0, 0.3]))
    scene.lamp_3 = np.array([rng.uniform(0.5, L[0] - 0.5), rng.uniform(0.5, L[1] - 0.5), L[2] - 0.2])
    scene.lamp_power = float(rng.uniform(0.0, 3.0))
    _light(scene, rng)
    scene.finish()
    return scene


def _floor_xy(rng: np.random.Generator, L: np.ndarray, margin: float) -> np.ndarray:
    """A random (x, y) on the floor of a room of size L (m), `margin` m from its walls."""
    return rng.uniform([margin, margin], L[:2] - margin)


def _add_cabinets(scene: Scene, rng: np.random.Generator, bank: TextureBank, L: np.ndarray) -> None:
    """3-10 cabinets, shelves, crates: against walls or free, some raised off the floor."""
    for _ in range(int(rng.integers(3, 11))):
        hx, hy, hz = rng.uniform(0.15, 1.0), rng.uniform(0.15, 0.6), rng.uniform(0.15, 1.1)
        yaw = float(rng.choice([0, np.pi / 2])) if rng.random() < 0.7 else rng.uniform(0, np.pi)
        xy = _floor_xy(rng, L, 0.2)
        if rng.random() < 0.5:  # push against a wall
            axis = int(rng.integers(0, 2))
            xy[axis] = hy + 0.01 if rng.random() < 0.5 else L[axis] - hy - 0.01
            yaw = np.pi / 2 if axis == 0 else 0.0
        z0 = 0.0 if rng.random() < 0.85 else rng.uniform(0.5, 1.5)
        scene.add(KIND_BOX, rot_z(yaw), [xy[0], xy[1], z0 + hz], [hx, hy, hz], material(rng, bank, OBJ_MAT, (0.2, 3)))
        scene.targets.append(np.array([xy[0], xy[1], z0 + hz]))


def _add_round_things(scene: Scene, rng: np.random.Generator, bank: TextureBank, L: np.ndarray) -> None:
    """Poles floor to ceiling (0-2), bins, columns, drums (0-3, sometimes tilted), balls (0-3)."""
    for _ in range(int(rng.integers(0, 3))):  # poles floor to ceiling
        r = rng.uniform(0.015, 0.08)
        xy = _floor_xy(rng, L, 0.3)
        scene.add(KIND_CYL, np.eye(3), [xy[0], xy[1], L[2] / 2], [r, r, L[2] / 2], material(rng, bank, OBJ_MAT, (0.2, 2)))
    for _ in range(int(rng.integers(0, 4))):  # bins, columns, drums (sometimes tilted)
        r, hz = rng.uniform(0.08, 0.45), rng.uniform(0.1, 0.7)
        xy = _floor_xy(rng, L, 0.5)
        R = np.eye(3) if rng.random() < 0.8 else random_rotation(rng)
        scene.add(KIND_CYL, R, [xy[0], xy[1], hz], [r, r, hz], material(rng, bank, OBJ_MAT, (0.2, 2)))
        scene.targets.append(np.array([xy[0], xy[1], hz]))
    for _ in range(int(rng.integers(0, 4))):  # balls, on the floor or floating
        r = rng.uniform(0.05, 0.5)
        xy = _floor_xy(rng, L, 0.5)
        z = r if rng.random() < 0.6 else rng.uniform(r, L[2] - r)
        scene.add(KIND_SPHERE, np.eye(3), [xy[0], xy[1], z], [r, r, r], material(rng, bank, OBJ_MAT, (0.2, 2)))


def _add_boards(scene: Scene, rng: np.random.Generator, bank: TextureBank, L: np.ndarray) -> None:
    """Slanted boards and panels (0-3), then pictures, posters, whiteboards on the walls (0-3)."""
    for _ in range(int(rng.integers(0, 4))):  # slanted boards and panels
        xy = _floor_xy(rng, L, 0.6)
        half = [rng.uniform(0.2, 1.2), rng.uniform(0.2, 1.0), rng.uniform(0.005, 0.03)]
        c = [xy[0], xy[1], rng.uniform(0.3, L[2] - 0.3)]
        scene.add(KIND_BOX, random_rotation(rng), c, half, material(rng, bank, OBJ_MAT, (0.2, 3)))
        scene.targets.append(np.array(c))
    for _ in range(int(rng.integers(0, 4))):  # pictures, posters, whiteboards on walls
        axis = int(rng.integers(0, 2))
        side = int(rng.integers(0, 2))
        hw, hh, thick = rng.uniform(0.2, 1.0), rng.uniform(0.2, 0.7), rng.uniform(0.005, 0.03)
        c = np.array([rng.uniform(0.8, L[0] - 0.8), rng.uniform(0.8, L[1] - 0.8), rng.uniform(0.9, L[2] - 0.8)])
        c[axis] = thick if side == 0 else L[axis] - thick
        R = rot_z(np.pi / 2) if axis == 0 else np.eye(3)
        pic = {"photo": 3, "text": 2, "noise": 1, "checkers": 0.5}
        scene.add(KIND_BOX, R, c, [hw, thick, hh], material(rng, bank, pic, (0.5, 2)))


def open_scene(rng: np.random.Generator, bank: TextureBank) -> Scene:
    """Ground plane, buildings and walls out to ~60 m, near poles and boxes, and sky (no depth)."""
    scene = Scene()
    scene.add(KIND_GROUND, np.eye(3), [0.0, 0.0, -1.0], [1e6, 1e6, 1.0], material(rng, bank, FLOOR_MAT, (0.5, 6)))
    scene.n_env = 1
    for _ in range(int(rng.integers(6, 20))):
        dist, ang = np.exp(rng.uniform(np.log(4), np.log(60))), rng.uniform(-np.pi, np.pi)
        h = np.array([rng.uniform(1, 12), rng.uniform(1, 8), rng.uniform(1, 15)])
        c = np.array([dist * np.cos(ang), dist * np.sin(ang), h[2]])
        scene.add(KIND_BOX, rot_z(rng.uniform(0, np.pi)), c, h, material(rng, bank, OBJ_MAT, (1, 10)))
        scene.targets.append(c)
    for _ in range(int(rng.integers(2, 10))):
        dist, ang = rng.uniform(1.5, 8), rng.uniform(-np.pi, np.pi)
        xy = np.array([dist * np.cos(ang), dist * np.sin(ang)])
        if rng.random() < 0.5:
            r, hz = rng.uniform(0.03, 0.2), rng.uniform(1, 4)
            scene.add(KIND_CYL, np.eye(3), [xy[0], xy[1], hz], [r, r, hz], material(rng, bank, OBJ_MAT, (0.2, 2)))
        else:
            h = rng.uniform(0.2, 1.2, 3)
            scene.add(KIND_BOX, rot_z(rng.uniform(0, np.pi)), [xy[0], xy[1], h[2]], h, material(rng, bank, OBJ_MAT, (0.3, 3)))
        scene.targets.append(np.array([xy[0], xy[1], 1.0]))
    scene.sky_rgb_3 = np.clip(rng.normal([0.55, 0.65, 0.85], 0.1), 0.2, 1.0)
    _light(scene, rng)
    scene.finish()
    return scene


def _light(scene: Scene, rng: np.random.Generator) -> None:
    """Directional light from above-ish, ambient, white-ish light colour."""
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.3
    scene.light_dir_3 = d / np.linalg.norm(d)
    scene.ambient = float(rng.uniform(0.25, 0.6))
    scene.diffuse = float(rng.uniform(0.2, 0.8))
    scene.light_rgb_3 = np.clip(rng.normal(1.0, 0.06, 3), 0.8, 1.2)


def add_gloss(scene: Scene, rng: np.random.Generator, share: float) -> None:
    """Make about `share` of the surfaces glossy (specular reflectance 0.1-0.6, lobe sharpness 20-1,000,
    log-uniform) and give the scene 2-4 bright environment lobes (ceiling lights, windows) to reflect,
    besides its light and lamp. Draws only from `rng`, so the scene itself is unchanged."""
    n = len(scene.kind_s)
    glossy = rng.random(n) < share
    scene.spec_s = np.where(glossy, rng.uniform(0.1, 0.6, n), 0.0)
    scene.sharp_s = np.exp(rng.uniform(np.log(20.0), np.log(1000.0), n))
    j = int(rng.integers(2, 5))
    d = rng.normal(size=(j, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.2  # from above, mostly
    scene.env_dir_j3 = d / np.linalg.norm(d, axis=1, keepdims=True)
    scene.env_amp_j = rng.uniform(0.5, 2.0, j)
