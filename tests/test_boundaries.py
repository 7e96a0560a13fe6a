"""The two worlds: cavr_jax never imports envs; neither imports train or eval."""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
FORBIDDEN = {"cavr_jax": {"envs", "train", "eval"}, "envs": {"train", "eval", "cavr_jax"}}


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module.split(".")[0]


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_import_boundaries(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    for f in files:
        bad = set(_imports(f)) & FORBIDDEN[package]
        assert not bad, f"{f.relative_to(ROOT)} imports {sorted(bad)}"


def test_agent_observation_has_no_ground_truth():
    import dataclasses

    from envs import env as E

    fields = {f.name for f in dataclasses.fields(E.Observation)}
    assert fields == {"rgb", "depth", "pose", "action_success", "holding"}
    # the simulator's frame cache (hit geoms, geom poses) lives beside it in State, not in it
    assert {f.name for f in dataclasses.fields(E.SimFrame)} == {"geom_id", "geom_xpos",
                                                                 "geom_xmat"}
    assert {"obs", "sim"} <= {f.name for f in dataclasses.fields(E.State)}


def test_action_ids_agree():
    from cavr_jax import actions as agent_actions
    from envs import actions as env_actions

    for name in env_actions.NAMES:
        assert getattr(agent_actions, name.upper()) == getattr(env_actions, name.upper())
    assert agent_actions.NUM_ACTIONS == env_actions.NUM_ACTIONS
