"""Matrix products in the simulator and the agent are float32 on every device.

JAX's default precision for a float32 `dot_general` is the device's fastest: TF32 (10 mantissa
bits) on an H100 or H200, float32 on the CPU; geometry at TF32 moves a point 5 m away by
about 2.5 mm. So that the simulator and the metrics are the same arithmetic on every device,
every product of the simulator (camera rays, the ray caster, shading, interaction, the
metrics, MJX's kinematics and physics) and of the agent's geometry and matching asks for
HIGHEST; only the learned networks (flax layers of `cavr_jax/pointnet2.py`, `visual_encoder.py`,
`semantic.py`) keep the default, as they were trained, and MJX keeps the products it sets
itself (HIGH in its convex collisions). Checked on the lowered episode program, whose ops
carry their source locations.
"""

import re

import jax

from envs import env as E
from eval import config as C
from eval import episode as EP

NETWORKS = ("cavr_jax/pointnet2.py", "cavr_jax/visual_encoder.py", "cavr_jax/semantic.py")
DOT = re.compile(r"stablehlo\.dot_general .*precision = \[(\w+), (\w+)\].*loc\((#loc\d*)\)$",
                 re.M)


def _source_files(text: str):
    """`loc` reference -> the source files of its whole call chain."""
    locs = dict(re.findall(r"^(#loc\d*) = (loc\(.*\))$", text, re.M))
    memo = {}

    def files(ref):
        if ref not in memo:
            memo[ref] = set()
            body = locs.get(ref, "")
            found = set(re.findall(r'"([^"]+\.py)":', body))
            for inner in re.findall(r"#loc\d*", body):
                found |= files(inner)
            memo[ref] = found
        return memo[ref]

    return files


def test_only_the_learned_networks_use_the_default_matmul_precision(roomr_small):
    arrays, _ = roomr_small
    cfg = EP.EpisodeConfig(agent="cavr", resolution=16, walk_steps=8, unshuffle_steps=8,
                           rearrange_steps=8, diff_capacity=256, settle_steps=4)
    _, models = C.load_models(cfg)  # the shipped encoder: its layers are in the program
    assert models.geometric is not None
    tasks = E.tasks_from_dataset(arrays, [0, 1])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    text = EP.episode_program(cfg).lower(EP.default_params(), tasks, models, keys).as_text(
        debug_info=True)
    files = _source_files(text)
    dots = DOT.findall(text)
    assert len(dots) > 100  # the simulator's, the agent's and the encoder's products
    default = [ref for lhs, rhs, ref in dots if "DEFAULT" in (lhs, rhs)]
    in_networks = [ref for ref in default
                   if any(f.endswith(n) for f in files(ref) for n in NETWORKS)]
    assert in_networks, "the encoder's layers should be in the program"
    outside = sorted({tuple(sorted(files(ref))) for ref in default if ref not in in_networks})
    assert not outside, f"float32 products at the default precision, from: {outside}"
    assert all(lhs in ("HIGHEST", "HIGH") for lhs, _, ref in dots if ref not in default)
