"""The baselines, agents of the CAVR agent's shape (`cavr_jax.agent`):

- `coverage`: CAVR with the coverage walkthrough (TIDEE-style random unseen cells), the
  paper's exploration ablation (`CAVRAgent(walk_policy="coverage")`, see `cavr_jax.registry`);
- `SemanticAgent`: CAVR with the semantic-search walkthrough (after MaSS: a learned prior of
  where objects lie, `cavr_jax.semantic`, handed over as `Models.semantic`), the third row of
  the paper's exploration ablation;
- `CategoryAgent`: CAVR whose matching is restricted to pairs of the same category label,
  labels handed over by the episode (`PlanInputs.labels`: a stand-in for a detector);
- `OracleAgent`: CAVR's exploration and executor, with the true changes as goals
  (`PlanInputs.truth_goals`): the executor's ceiling;
- `NullAgent`: RoomR's do-nothing baseline (`DONE` at every step, no goals).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from cavr_jax import actions as A
from cavr_jax import executor, exploration, semantic
from cavr_jax.agent import AgentConfig, CAVRAgent, Models, PlanInputs


@dataclasses.dataclass(frozen=True)
class SemanticAgent(CAVRAgent):
    """CAVR whose walkthrough is semantic search (`exploration.semantic_step`); the unshuffle
    retraces it, as CAVR's does."""

    def walk(self, nav, obs, explore_params, models: Models):
        if models.semantic is None:
            raise ValueError("the semantic agent needs Models.semantic (load_semantic_model).")
        x = self.cfg.explore
        prior = lambda m: semantic.object_prior(models.semantic, m, x)  # noqa: E731
        return exploration.semantic_step(nav, obs, explore_params, x, prior)


@dataclasses.dataclass(frozen=True)
class CategoryAgent(CAVRAgent):
    """CAVR, but only same-label pairs match (labels from `PlanInputs.labels`)."""

    def allowed(self, moved, prot, inputs: PlanInputs):
        lm = inputs.labels(moved.centroid, moved.valid, 0)
        lp = inputs.labels(prot.centroid, prot.valid, 1)
        return (lm[:, None] == lp[None, :]) & (lm[:, None] >= 0)


@dataclasses.dataclass(frozen=True)
class OracleAgent(CAVRAgent):
    """CAVR's exploration and executor with the true changes as goals."""

    def goals(self, moved, prot, params, inputs: PlanInputs):
        pick, place, valid = inputs.truth_goals
        return pick, place, valid, valid.sum(), jnp.full(moved.valid.shape, -1, jnp.int32)


class NullState(NamedTuple):
    steps: Array  # () int32, steps seen (nothing else to remember)


@dataclasses.dataclass(frozen=True)
class NullAgent:
    """RoomR's do-nothing baseline: the room ends as shuffled. `DONE` at every step; it
    declares itself `passive`, so the episode program scores the shuffled room without
    running its stages."""

    cfg: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    passive = True  # a class attribute, not a field: it never acts

    def init(self, key: Array) -> NullState:
        del key
        return NullState(jnp.int32(0))

    def _done(self, state: NullState):
        return NullState(state.steps + 1), jnp.int32(A.DONE)

    def walkthrough_step(self, state, obs, params, budget=None, models=None):
        state, action = self._done(state)
        return state, action, {}

    def start_unshuffle(self, state):
        return state

    def unshuffle_step(self, state, obs, params, models=None):
        state, action = self._done(state)
        return state, action, {"aligned_frame": jnp.int32(-1)}

    def plan(self, state, params, inputs: PlanInputs = PlanInputs()):
        zero = jnp.int32(0)
        return state, {"entities_moved": zero, "entities_protruding": zero,
                       "entities_dropped": zero, "matches": zero, "overflow_moved": zero,
                       "overflow_protruding": zero}

    def rearrange_step(self, state, obs, nav_budget):
        state, action = self._done(state)
        return state, action, jnp.zeros(3, jnp.float32), {}

    def report(self, state) -> dict:
        return executor.empty_report()


__all__ = ["CategoryAgent", "NullAgent", "OracleAgent", "SemanticAgent"]
