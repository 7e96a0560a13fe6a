"""The agents, in one registry: name -> how to build it and what it needs.

`needs` says what the episode must hand the agent at planning time (`agent.PlanInputs`):
`encoder` (the PointNet++ parameters), `labels` (a category label per entity, from the
simulator's truth: a stand-in for a detector), `truth` (the true changes). The CLI, the
jobs and the benches read this table; adding an agent is one module and one line here
(docs/AGENTS.md).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from cavr_jax.agent import AgentConfig, CAVRAgent
from cavr_jax.baselines import CategoryAgent, NullAgent, OracleAgent

NEEDS = ("encoder", "labels", "truth")


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    name: str
    make: Callable[[AgentConfig], object]  # AgentConfig -> agent
    needs: tuple[str, ...]
    summary: str

    def __post_init__(self):
        bad = set(self.needs) - set(NEEDS)
        if bad:
            raise ValueError(f"agent {self.name}: unknown needs {sorted(bad)}; "
                             f"allowed: {', '.join(NEEDS)}")


def _coverage(cfg: AgentConfig) -> CAVRAgent:
    return CAVRAgent(cfg, walk_policy="coverage")


AGENTS: dict[str, AgentSpec] = {s.name: s for s in (
    AgentSpec("cavr", CAVRAgent, ("encoder",),
              "closer-aligned-retrace walkthrough, diff-cloud, matching (the paper's method)"),
    AgentSpec("coverage", _coverage, ("encoder",),
              "CAVR with the coverage walkthrough (exploration ablation)"),
    AgentSpec("category", CategoryAgent, ("encoder", "labels"),
              "CAVR matching only within ground-truth shape families (detector stand-in)"),
    AgentSpec("oracle", OracleAgent, ("truth",),
              "the true changes handed to CAVR's executor (the executor's ceiling)"),
    AgentSpec("null", NullAgent, (),
              "RoomR's do-nothing baseline"),
)}


def agent_names() -> tuple[str, ...]:
    return tuple(AGENTS)


def make_agent(name: str, cfg: AgentConfig):
    """The agent called `name`, built for `cfg`. Raises ValueError for an unknown name."""
    if name not in AGENTS:
        raise ValueError(f"Unknown agent '{name}'; known: {', '.join(AGENTS)}.")
    return AGENTS[name].make(cfg)
