"""Levels of the task generator, and the hard level's household palette.

A dataset is made at one *level*: `standard` (one random hue per object, checker or stripe
textures, no clutter; the level every figure before generator 2.1 was measured on) or `hard`
(AI2-THOR-like rooms: a shared, muted palette of household materials, look-alike sets,
non-moving clutter on surfaces, objects inside cupboards, kitchens with about ten openables).

A hard room has more slots than a standard one (clutter, openables, furniture boxes), so it
fills its own MJCF template: the *template family* `roomr_hard` or `mrmir_hard`. Everything in
`envs` that compiles or indexes a template takes a template family; what depends only on the
task family (floor plans, budgets, change slots, split sizes) asks `task_family`.
"""

from __future__ import annotations

import numpy as np

LEVELS = ("standard", "hard")
_SUFFIX = {"standard": "", "hard": "_hard"}


def template_family(family: str, level: str = "standard") -> str:
    """The template family of a task family ('roomr', 'mrmir') at `level`."""
    if level not in LEVELS:
        raise ValueError(f"Unknown level '{level}'; known: {', '.join(LEVELS)}.")
    return family + _SUFFIX[level]


def task_family(family: str) -> str:
    """'roomr_hard' -> 'roomr': the task family a template family belongs to."""
    return family.removesuffix("_hard")


def level_of(family: str) -> str:
    """'roomr_hard' -> 'hard', 'roomr' -> 'standard'."""
    return "hard" if family.endswith("_hard") else "standard"


# ----------------------------------------------------------------------------- palette
# Household materials: (name, rgb, texture kind, cycles per metre, contrast). Texture kinds
# as in `envs.objects` (0 plain, 1 checker, 2 stripes): wood is fine low-contrast stripes
# (grain), fabric a fine low-contrast checker (weave), the rest plain or nearly so.
PALETTE = (
    ("oak", (0.62, 0.46, 0.30), 2, 28.0, 0.16),
    ("walnut", (0.38, 0.26, 0.17), 2, 24.0, 0.18),
    ("pine", (0.78, 0.64, 0.45), 2, 32.0, 0.14),
    ("white", (0.90, 0.90, 0.88), 0, 1.0, 0.0),
    ("cream", (0.88, 0.84, 0.74), 0, 1.0, 0.0),
    ("light_grey", (0.72, 0.72, 0.72), 0, 1.0, 0.0),
    ("grey", (0.52, 0.52, 0.53), 1, 40.0, 0.08),
    ("charcoal", (0.26, 0.26, 0.28), 1, 40.0, 0.10),
    ("beige", (0.80, 0.72, 0.60), 1, 45.0, 0.10),
    ("taupe", (0.58, 0.53, 0.48), 1, 45.0, 0.10),
    ("black", (0.13, 0.13, 0.14), 0, 1.0, 0.0),
    ("steel", (0.66, 0.68, 0.71), 2, 60.0, 0.06),
    ("navy", (0.20, 0.25, 0.40), 1, 45.0, 0.10),  # the few accents
    ("terracotta", (0.68, 0.38, 0.28), 0, 1.0, 0.0),
    ("sage", (0.56, 0.63, 0.52), 0, 1.0, 0.0),
    ("mustard", (0.78, 0.64, 0.30), 0, 1.0, 0.0),
)
NUM_MATERIALS = len(PALETTE)
WOODS = (0, 1, 2)
_WEIGHTS = np.array([1.2, 1.0, 1.0, 1.4, 1.0, 1.0, 1.0, 0.8, 1.0, 0.8, 0.6, 0.6,
                     0.35, 0.35, 0.35, 0.35])
MATERIAL_WEIGHTS = _WEIGHTS / _WEIGHTS.sum()


def draw_material(rng: np.random.Generator, choices=None) -> int:
    """A palette index: weighted over the whole palette, or uniform over `choices`."""
    if choices is not None:
        return int(choices[rng.integers(len(choices))])
    return int(rng.choice(NUM_MATERIALS, p=MATERIAL_WEIGHTS))


def material_look(rng: np.random.Generator, material: int, jitter: float = 0.03
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (3,), texture (4,)) of one surface of `material`: its colour with a small
    brightness jitter and its procedural texture at a random phase."""
    _, rgb, kind, cycles, contrast = PALETTE[material]
    rgb = np.clip(np.asarray(rgb) * (1.0 + rng.uniform(-jitter, jitter)), 0.0, 1.0)
    return rgb, np.array([kind, cycles, contrast, rng.uniform()])
