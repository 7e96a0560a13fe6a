"""The agent registry and the agent interface: every agent has the phases, and the example of
docs/AGENTS.md (a random agent) runs through the episode program after one registry line."""

import dataclasses
import pathlib
import re
import types

import jax
import numpy as np
import pytest

from cavr_jax import registry
from cavr_jax.registry import AGENTS, AgentSpec

PHASES = ("init", "walkthrough_step", "start_unshuffle", "unshuffle_step", "plan",
          "rearrange_step", "report")
DOC = pathlib.Path(__file__).resolve().parent.parent / "docs" / "AGENTS.md"


def test_every_agent_has_the_phases_and_known_needs():
    from cavr_jax.agent import AgentConfig

    assert set(AGENTS) == {"cavr", "coverage", "semantic", "category", "oracle", "null"}
    assert AGENTS["semantic"].needs == ("encoder", "semantic")
    for name, spec in AGENTS.items():
        agent = spec.build(AgentConfig())
        assert all(callable(getattr(agent, p, None)) for p in PHASES), name
        assert set(spec.needs) <= set(registry.NEEDS)
    assert AGENTS["oracle"].needs == ("truth",) and "labels" in AGENTS["category"].needs
    assert registry.make_agent("coverage", AgentConfig()).walk_policy == "coverage"
    with pytest.raises(ValueError, match="unknown needs"):
        AgentSpec("x", object, ("gps",), "")
    with pytest.raises(ValueError, match="Unknown agent 'robot'"):
        registry.make_agent("robot", AgentConfig())


def _doc_example():
    code = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)[0]
    module = types.ModuleType("random_agent")
    exec(compile(code, str(DOC), "exec"), module.__dict__)
    return module.RandomAgent


def test_the_documented_random_agent_runs_an_episode(monkeypatch):
    from envs import dataset as ds
    from envs import env as E
    from eval import episode as EP
    from eval import results as R

    RandomAgent = _doc_example()
    monkeypatch.setitem(AGENTS, "random", AgentSpec("random", RandomAgent, (), "random moves"))
    arrays, _ = ds.generate("roomr", "val", episodes=2, seed=0, workers=1)
    cfg = EP.EpisodeConfig(agent="random", resolution=8, walk_steps=6, unshuffle_steps=6,
                           rearrange_steps=6, settle_steps=5, diff_capacity=64,
                           max_entities=2, use_encoder=False)
    task = jax.tree.map(lambda x: x[0], E.tasks_from_dataset(arrays, [0]))
    out = jax.jit(lambda t, k: EP.run_episode(cfg, EP.default_params(), t, None, k))(
        task, jax.random.PRNGKey(0))
    R.check_output(out)  # every declared result key is there
    assert int(out["steps_walkthrough"]) == 7  # it never says DONE: the stage's every step
    assert float(out["energy_remaining"]) == pytest.approx(1.0)  # it touches nothing
    assert float(out["picked"]) == 0 and np.isfinite(float(out["coverage"]))


def test_a_missing_result_key_is_an_error():
    from eval import results as R

    out = {k: np.zeros(1) for k in R.PROGRAM_KEYS if k != "matches"}
    with pytest.raises(R.MissingResultError, match="matches"):
        R.episode_rows({}, [0], out)
    assert dataclasses.is_dataclass(R.KEYS[0])
