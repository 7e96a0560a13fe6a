"""The agents, in one registry: name -> how to build it and what it needs.

`needs` says what the episode must hand the agent at planning time (`agent.PlanInputs`):
`encoder` (the PointNet++ parameters), `semantic` (the semantic search network), `labels` (a category label per entity, from the
simulator's truth: a stand-in for a detector), `truth` (the true changes). The CLI, the
jobs and the benches read this table; adding an agent is one module and one line here
(docs/AGENTS.md). The classes are named by path and imported when an agent is made, so
reading the table (the CLI's help) imports no JAX.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable

NEEDS = ("encoder", "labels", "truth", "semantic")


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """One agent: `make` is its class (or any callable `AgentConfig -> agent`) or the
    "module:name" path of one; `options` are passed to it beside the config."""

    name: str
    make: str | Callable
    needs: tuple[str, ...]
    summary: str
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self):
        bad = set(self.needs) - set(NEEDS)
        if bad:
            raise ValueError(f"agent {self.name}: unknown needs {sorted(bad)}; "
                             f"allowed: {', '.join(NEEDS)}")

    def build(self, cfg):
        make = self.make
        if isinstance(make, str):
            module, _, attr = make.partition(":")
            make = getattr(importlib.import_module(module), attr)
        return make(cfg, **dict(self.options))


AGENTS: dict[str, AgentSpec] = {s.name: s for s in (
    AgentSpec("cavr", "cavr_jax.agent:CAVRAgent", ("encoder",),
              "closer-aligned-retrace walkthrough, diff-cloud, matching (the paper's method)"),
    AgentSpec("coverage", "cavr_jax.agent:CAVRAgent", ("encoder",),
              "CAVR with the coverage walkthrough (exploration ablation)",
              (("walk_policy", "coverage"),)),
    AgentSpec("semantic", "cavr_jax.baselines:SemanticAgent", ("encoder", "semantic"),
              "CAVR with a semantic-search walkthrough (MaSS-style learned object prior)"),
    AgentSpec("category", "cavr_jax.baselines:CategoryAgent", ("encoder", "labels"),
              "CAVR matching only within ground-truth shape families (a detector stand-in)"),
    AgentSpec("oracle", "cavr_jax.baselines:OracleAgent", ("truth",),
              "the true changes handed to CAVR's executor (the executor's ceiling)"),
    AgentSpec("null", "cavr_jax.baselines:NullAgent", (),
              "RoomR's do-nothing baseline"),
)}


def make_agent(name: str, cfg):
    """The agent called `name`, built for `cfg` (an `AgentConfig`). Raises ValueError for an
    unknown name."""
    if name not in AGENTS:
        raise ValueError(f"Unknown agent '{name}'; known: {', '.join(AGENTS)}.")
    return AGENTS[name].build(cfg)
