"""The unshuffle retrace: walk the walkthrough's recorded poses again, aligning frames.

Walk the recorded poses in order; unshuffle frame ``u`` is aligned with walkthrough frame
``k`` (``align[u] = k``, else -1) when lattice position, heading and pitch step agree (the
simulator keeps the agent on the lattice). A pose unreachable on the current map, or not
reached in ``retrace_patience`` steps, is skipped for the next reachable, different one.
One-room step functions, as in ``cavr_jax.exploration`` (state, config and the perception,
navigation and idling helpers are shared with it).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from cavr_jax import actions as A
from cavr_jax.navigation import (
    AgentState,
    ExploreConfig,
    idle,
    lattice_pose,
    nav_action,
    perceive,
    pitch_action,
    reach_from,
    init_agent_state,
)
from cavr_jax.planning import UNREACHABLE


def start_retrace(state: AgentState, cfg: ExploreConfig, keep_map: bool = True) -> AgentState:
    """Unshuffle-phase state: keeps the recorded walkthrough (and the map unless told not to),
    clears the blocked cells, counters and alignment."""
    fresh = init_agent_state(cfg, state.key)
    return fresh._replace(
        map=state.map if keep_map else fresh.map, traj=state.traj, traj_len=state.traj_len
    )


def retrace_step(state: AgentState, obs, cfg: ExploreConfig) -> tuple[AgentState, Array]:
    """One unshuffle retrace step (state from ``start_retrace``; obs, cfg as ``explore_step``).

    Returns:
      ``(state, action_id)``; ``state.align[u]``: walkthrough frame aligned with unshuffle
      frame ``u`` (or -1); ``DONE`` after the last pose or ``retrace_budget`` actions.
    """
    st, free, pos, heading, pitch = perceive(state, obs, cfg)
    lx, ly = cfg.lat_shape
    n = st.traj_len
    rp, rh, rpi = lattice_pose(st.traj, cfg)
    d_from = reach_from(free, pos, heading, cfg)
    reach = d_from[rp[:, 0], rp[:, 1], rh] < UNREACHABLE
    idx = jnp.arange(st.traj.shape[0])

    def next_after(k, need_reach):
        kk = jnp.clip(k, 0, idx.shape[0] - 1)
        same = (rp == rp[kk]).all(-1) & (rh == rh[kk]) & (rpi == rpi[kk])
        m = (idx < n) & (idx > k) & ~same & (reach | (not need_reach))
        return jnp.where(m.any(), jnp.argmax(m), n).astype(jnp.int32)

    def skip(k, stale):
        bad = (k < n) & (~reach[jnp.clip(k, 0, idx.shape[0] - 1)] | stale)
        return jnp.where(bad, next_after(k, True), k)

    k = skip(st.ptr, st.ptr_steps >= cfg.retrace_patience)
    kk = jnp.clip(k, 0, idx.shape[0] - 1)
    match = (k < n) & (pos == rp[kk]).all() & (heading == rh[kk]) & (pitch == rpi[kk])
    align = st.align.at[st.u].set(jnp.where(match, k, -1), mode="drop")
    k = skip(jnp.where(match, next_after(k, False), k), False)
    kk = jnp.clip(k, 0, idx.shape[0] - 1)
    goal_mask = jnp.zeros((lx, ly, 4), jnp.bool_).at[rp[kk, 0], rp[kk, 1], rh[kk]].set(True)
    nav = nav_action(free, goal_mask, pos, heading, cfg)
    action = jnp.where(pitch != rpi[kk], pitch_action(pitch, rpi[kk]), nav)
    action = jnp.where((k >= n) | (st.u >= cfg.retrace_budget), A.DONE, action).astype(jnp.int32)
    new = st._replace(
        last_action=action,
        done=action == A.DONE,
        ptr=k,
        ptr_steps=jnp.where(k != st.ptr, 0, st.ptr_steps + 1),
        u=st.u + 1,
        align=align,
    )
    return idle(state, new, action)
