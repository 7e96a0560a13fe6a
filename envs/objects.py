"""The object library: parametric shape families built from MJX-safe primitives.

Families are the generator's private notion (and the metrics' and the category baseline's);
the agent never sees them. Every instance is made of at most one part of each *part slot*
(two boxes, one sphere, one capsule), the fixed layout every object slot of the MJCF template
has, so one compiled program serves every object. An instance carries its own sizes, colours
and procedural texture parameters; its parts are centred so that the object's frame is the
centre of its oriented bounding box (the box the RoomR metrics use).
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Part slots of every object, in template order.
PART_SLOTS = ("box_a", "box_b", "sphere", "capsule")
NUM_PARTS = len(PART_SLOTS)

# Texture kinds understood by the renderer: [kind, cycles per metre, contrast, phase].
TEX_PLAIN, TEX_CHECKER, TEX_STRIPES = 0, 1, 2

_Q_ID = np.array([1.0, 0.0, 0.0, 0.0])
_Q_X90 = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])  # capsule axis z -> -y
_Q_Y90 = np.array([np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0])  # capsule axis z -> x


@dataclasses.dataclass
class ObjectInstance:
    """One generated object (numpy, host side).

    Attributes:
      family: index into FAMILIES.
      size: (4, 3) MuJoCo geom sizes per part slot (box half-extents; sphere (r, 0, 0);
        capsule (r, half_length, 0)).
      pos: (4, 3) part positions in the object frame.
      quat: (4, 4) part orientations (w, x, y, z) in the object frame.
      active: (4,) bool, which part slots the instance uses.
      rgba: (4, 4) colours per part.
      texture: (4, 4) texture parameters per part.
      half_extents: (3,) half-extents of the object's oriented bounding box.
      mass: kg.
    """

    family: int
    size: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    active: np.ndarray
    rgba: np.ndarray
    texture: np.ndarray
    half_extents: np.ndarray
    mass: float


def quat_to_mat(q, xp=np):
    """(..., 4) (w, x, y, z) unit quaternions -> (..., 3, 3) rotation matrices; `xp` is the
    array module (NumPy for the generator, `jax.numpy` in `envs.truth`)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        xp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        xp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _part_extent(slot: int, size, pos, quat):
    """Axis-aligned bounds (lo, hi) of one part in the object frame."""
    rot = quat_to_mat(quat)
    if slot < 2:  # box
        half = np.abs(rot) @ size
    elif slot == 2:  # sphere
        half = np.full(3, size[0])
    else:  # capsule along its local z
        half = np.abs(rot[:, 2]) * size[1] + size[0]
    return pos - half, pos + half


class _Builder:
    """Collects parts for one instance; `finish` centres them on their bounding box."""

    def __init__(self, rng: np.random.Generator, family: int):
        self.rng = rng
        self.family = family
        self.size = np.zeros((NUM_PARTS, 3))
        self.pos = np.zeros((NUM_PARTS, 3))
        self.quat = np.tile(_Q_ID, (NUM_PARTS, 1))
        self.active = np.zeros(NUM_PARTS, bool)
        base = _random_colour(rng)
        self.rgba = np.tile(np.append(base, 1.0), (NUM_PARTS, 1))
        self.texture = np.zeros((NUM_PARTS, 4))
        kind = rng.choice([TEX_PLAIN, TEX_CHECKER, TEX_STRIPES], p=[0.4, 0.3, 0.3])
        self.texture[:] = [kind, rng.uniform(8, 30), rng.uniform(0.15, 0.5), rng.uniform(0, 1)]

    def box(self, half, pos=(0, 0, 0), quat=_Q_ID, second=False, colour=None):
        self._add(1 if second else 0, (*half,), pos, quat, colour)

    def sphere(self, radius, pos=(0, 0, 0), colour=None):
        self._add(2, (radius, 0.0, 0.0), pos, _Q_ID, colour)

    def capsule(self, radius, half_length, pos=(0, 0, 0), quat=_Q_ID, colour=None):
        self._add(3, (radius, half_length, 0.0), pos, quat, colour)

    def _add(self, slot, size, pos, quat, colour):
        assert not self.active[slot], f"part slot {PART_SLOTS[slot]} used twice"
        self.size[slot] = size
        self.pos[slot] = pos
        self.quat[slot] = quat
        self.active[slot] = True
        if colour is not None:
            self.rgba[slot, :3] = colour

    def u(self, lo, hi):
        return float(self.rng.uniform(lo, hi))

    def finish(self) -> ObjectInstance:
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for s in np.flatnonzero(self.active):
            a, b = _part_extent(s, self.size[s], self.pos[s], self.quat[s])
            lo, hi = np.minimum(lo, a), np.maximum(hi, b)
        centre = 0.5 * (lo + hi)
        pos = np.where(self.active[:, None], self.pos - centre, 0.0)
        half = 0.5 * (hi - lo)
        volume = float(np.prod(2 * half))
        return ObjectInstance(
            family=self.family,
            size=np.where(self.active[:, None], self.size, 1e-3),
            pos=pos,
            quat=self.quat.copy(),
            active=self.active.copy(),
            rgba=np.where(self.active[:, None], self.rgba, [0, 0, 0, 0]),
            texture=self.texture.copy(),
            half_extents=half,
            mass=float(np.clip(300.0 * volume, 0.05, 5.0)),
        )


def _random_colour(rng) -> np.ndarray:
    hue = rng.uniform()
    sat = rng.uniform(0.25, 0.9)
    val = rng.uniform(0.35, 0.95)
    i = int(hue * 6) % 6
    f = hue * 6 - int(hue * 6)
    p, q, t = val * (1 - sat), val * (1 - f * sat), val * (1 - (1 - f) * sat)
    return np.array([(val, t, p), (q, val, p), (p, val, t), (p, q, val), (t, p, val),
                     (val, p, q)][i])


# ----------------------------------------------------------------------------- families
def _book(b):
    b.box((b.u(0.07, 0.13), b.u(0.05, 0.09), b.u(0.01, 0.03)))


def _cardboard_box(b):
    b.box((b.u(0.06, 0.2), b.u(0.06, 0.2), b.u(0.05, 0.15)))


def _ball(b):
    b.sphere(b.u(0.04, 0.13))


def _mug(b):
    r, h = b.u(0.035, 0.05), b.u(0.01, 0.03)
    b.capsule(r, h)
    b.box((0.01, 0.008, h + 0.6 * r), pos=(r + 0.01, 0, 0))


def _bottle(b):
    r, h = b.u(0.025, 0.045), b.u(0.05, 0.12)
    b.capsule(r, h)
    b.sphere(0.6 * r, pos=(0, 0, h + r + 0.3 * r))


def _bowl(b):
    r = b.u(0.06, 0.11)
    b.box((r, r, 0.012), pos=(0, 0, -0.02))
    b.sphere(0.8 * r, pos=(0, 0, 0.02 - 0.5 * r))


def _plate(b):
    s = b.u(0.08, 0.14)
    b.box((s, s, b.u(0.006, 0.012)))


def _lamp(b):
    base, pole = b.u(0.06, 0.1), b.u(0.1, 0.2)
    b.box((base, base, 0.015), pos=(0, 0, 0))
    b.capsule(0.012, pole, pos=(0, 0, pole + 0.015))
    b.sphere(b.u(0.06, 0.1), pos=(0, 0, 2 * pole + 0.05), colour=(0.95, 0.92, 0.8))


def _vase(b):
    r = b.u(0.05, 0.1)
    b.sphere(r)
    b.capsule(0.45 * r, b.u(0.03, 0.08), pos=(0, 0, r))


def _apple(b):
    r = b.u(0.035, 0.055)
    b.sphere(r)
    b.box((0.004, 0.004, 0.012), pos=(0, 0, r + 0.01), colour=(0.3, 0.2, 0.1))


def _pen(b):
    b.capsule(b.u(0.005, 0.01), b.u(0.05, 0.08), quat=_Q_Y90)


def _laptop(b):
    w, d = b.u(0.14, 0.2), b.u(0.1, 0.14)
    b.box((w, d, 0.01), pos=(0, 0, 0))
    b.box((w, d, 0.006), pos=(0, 0, 0.017), second=True, colour=(0.15, 0.15, 0.18))


def _phone(b):
    b.box((b.u(0.03, 0.045), b.u(0.06, 0.085), 0.005))


def _remote(b):
    w = b.u(0.02, 0.03)
    b.box((w, b.u(0.07, 0.11), 0.012))
    b.sphere(0.6 * w, pos=(0, 0.04, 0.012))


def _can(b):
    b.capsule(b.u(0.03, 0.04), b.u(0.02, 0.04))


def _candle(b):
    r, h = b.u(0.015, 0.03), b.u(0.03, 0.08)
    b.capsule(r, h)
    b.sphere(0.5 * r, pos=(0, 0, h + r + 0.01), colour=(1.0, 0.75, 0.2))


def _pillow(b):
    b.box((b.u(0.18, 0.3), b.u(0.12, 0.2), b.u(0.04, 0.08)))


def _teddy(b):
    r = b.u(0.06, 0.1)
    b.box((r, 0.7 * r, r))
    b.sphere(0.8 * r, pos=(0, 0, 1.7 * r))
    b.capsule(0.3 * r, 1.2 * r, pos=(0, 0, 0.3 * r), quat=_Q_Y90)


def _kettle(b):
    r = b.u(0.07, 0.1)
    b.sphere(r)
    b.capsule(0.15 * r, 0.5 * r, pos=(r, 0, 0.1 * r), quat=_Q_Y90)
    b.box((0.01, 0.01, 0.4 * r), pos=(-r - 0.01, 0, 0.2 * r))


def _shoe(b):
    ln, w = b.u(0.1, 0.15), b.u(0.035, 0.05)
    b.box((ln, w, 0.015))
    b.box((0.5 * ln, w, 0.04), pos=(-0.4 * ln, 0, 0.05), second=True)


def _dumbbell(b):
    ln = b.u(0.06, 0.12)
    b.capsule(0.015, ln, quat=_Q_Y90)
    w = b.u(0.03, 0.05)
    b.box((0.02, w, w), pos=(ln, 0, 0))
    b.box((0.02, w, w), pos=(-ln, 0, 0), second=True)


def _toy_car(b):
    ln, w = b.u(0.06, 0.1), b.u(0.03, 0.05)
    b.box((ln, w, 0.02), pos=(0, 0, 0.02))
    b.box((0.5 * ln, 0.9 * w, 0.018), pos=(-0.1 * ln, 0, 0.058), second=True)
    b.capsule(0.015, w + 0.01, pos=(0.6 * ln, 0, 0.0), quat=_Q_X90, colour=(0.1, 0.1, 0.1))


def _spray_bottle(b):
    w = b.u(0.03, 0.045)
    b.box((w, 0.6 * w, b.u(0.07, 0.1)))
    b.capsule(0.008, 0.03, pos=(0.03, 0, 0.11), quat=_Q_Y90)


def _statue(b):
    s = b.u(0.04, 0.07)
    b.box((s, s, 0.03))
    b.capsule(0.5 * s, 1.2 * s, pos=(0, 0, 0.03 + 1.7 * s))
    b.sphere(0.7 * s, pos=(0, 0, 0.03 + 3.4 * s))


def _towel(b):
    b.box((b.u(0.12, 0.2), b.u(0.08, 0.12), b.u(0.015, 0.03)))


def _pot(b):
    r = b.u(0.08, 0.12)
    b.box((r, r, 0.6 * r))
    b.capsule(0.012, 0.6 * r, pos=(0, 0, 0.4 * r), quat=_Q_Y90)  # handle bar through pot
    b.sphere(0.15 * r, pos=(0, 0, 0.6 * r + 0.1 * r))


FAMILIES = (
    ("book", _book), ("cardboard_box", _cardboard_box), ("ball", _ball), ("mug", _mug),
    ("bottle", _bottle), ("bowl", _bowl), ("plate", _plate), ("lamp", _lamp),
    ("vase", _vase), ("apple", _apple), ("pen", _pen), ("laptop", _laptop),
    ("phone", _phone), ("remote", _remote), ("can", _can), ("candle", _candle),
    ("pillow", _pillow), ("teddy", _teddy), ("kettle", _kettle), ("shoe", _shoe),
    ("dumbbell", _dumbbell), ("toy_car", _toy_car), ("spray_bottle", _spray_bottle),
    ("statue", _statue), ("towel", _towel), ("pot", _pot),
)
FAMILY_NAMES = tuple(name for name, _ in FAMILIES)
NUM_FAMILIES = len(FAMILIES)


def sample_instance(rng: np.random.Generator, family: int, look=None) -> ObjectInstance:
    """Draws one instance of `family` with its own size, colour and texture.

    `look` = (rgb, texture) gives the instance that material instead of a random hue (the hard
    level's palette, `envs.levels`; parts with a colour of their own, such as a lamp's bulb,
    keep it). Instances drawn with one look differ only in size and detail: look-alikes.
    """
    if not 0 <= family < NUM_FAMILIES:
        raise ValueError(f"family {family} is out of range 0..{NUM_FAMILIES - 1}")
    b = _Builder(rng, family)
    base = b.rgba[0, :3].copy()
    FAMILIES[family][1](b)
    if look is not None:  # parts left at the random base hue take the material's colour
        plain = np.all(b.rgba[:, :3] == base, axis=1)
        b.rgba[plain, :3] = look[0]
        b.texture[:] = look[1]
    return b.finish()
