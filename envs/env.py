"""The rearrangement environment: a functional single-room API, vmapped outside.

`reset(task, stage) -> State` and `step(state, action, point) -> State`; `State.obs` is the
agent's typed `Observation` of docs/CONVENTIONS.md (rgb, depth, pose, action_success, holding,
and nothing else); the simulator's own cache of that frame (the hit-geom image and the geom
poses the next step reuses) is `State.sim`, a `SimFrame`. Everything is
fixed-shape: a room that is done idles (every action a no-op), out-of-range actions are a
no-op that reports failure, and no branch depends on a traced value.

Interactions follow RoomR 2023's rules (`envs.interaction`, docs/CONVENTIONS.md) and are
kinematic inside the step: a picked-up object leaves the room for the hand, a snapped one
goes to its goal pose, any other drop falls straight down from the hand onto what is below.
The episode program then settles the whole room with batched `mjx.step` (`settle_state`)
once, at the end of the unshuffle stage, before the metrics: every object but the held one
is free, so a fallen object can tip, slide and knock others. Putting physics inside every
step would make every room of a batch pay for it on every step.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from envs.quiet_mjx import mjx

from envs import actions as A
from envs import mjx_model, observe
from envs import interaction as rules
from envs import truth
from envs.camera import CameraConfig
from envs.navigation import CAMERA_HEIGHT, LATTICE
from envs.render_ref import render_ref

WALKTHROUGH, UNSHUFFLE = 0, 1
STEP = LATTICE  # m per move: one lattice cell
AGENT_RADIUS = 0.2
PITCH_MIN, PITCH_MAX = -2, 1  # in 30 degree steps: -60 .. +30 degrees
BAND = (0.03, 1.8)  # heights at which geometry blocks the agent's disc
UPRIGHT_DEG = 1.0  # a box with an axis this near the vertical blocks with its own footprint


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static environment configuration.

    Attributes:
      family: template family, 'roomr' or 'mrmir', or their hard level's ('roomr_hard',
        'mrmir_hard'; `envs.levels`).
      camera: the agent's camera.
      renderer: 'fast' (the fused ray caster) or 'ref' (vmapped `mjx.ray`: depth and geom id
        only, RGB black; the reference for benchmarks).
      render_capacity: static per-type candidate counts of the fast renderer
        (`observe.render_capacity` of the rooms to be run), or None to test every geom.
      ray_chunk: candidates per scan step of the step's few visibility and placement rays
        (one per object slot, or one); None (default) tests a whole geom type in one
        broadcast instead of one sequential scan step (on a GPU, one kernel) per geom.
      render_kernel: the fast renderer's frame kernel (`observe.KERNELS`): "scan" (default,
        a `lax.scan` over candidates), "pallas" (the nearest-hit search as one Pallas kernel
        with tile culling, ``envs.raycast_pallas``; the fastest on an H100, in interpret mode
        and slow on a CPU) or "pallas-shade" (search and shading in one Pallas kernel,
        ``envs.render_pallas``); same frames from each.
      render_chunk: candidates per scan step of the "scan" kernel's frame search (1,
        default; None: a whole geom type at once); the Pallas kernels ignore it.
    """

    family: str = "roomr"
    camera: CameraConfig = CameraConfig(resolution=64)
    renderer: str = "fast"
    render_capacity: tuple[int, ...] | None = None
    ray_chunk: int | None = None
    render_kernel: str = "scan"
    render_chunk: int | None = 1

    def __post_init__(self):
        if self.render_kernel not in observe.KERNELS:
            raise ValueError(f"render_kernel must be one of {', '.join(observe.KERNELS)}, "
                             f"got {self.render_kernel!r}.")
        c = self.render_chunk
        if c is not None and (isinstance(c, bool) or not isinstance(c, (int, np.integer))
                              or c <= 0):
            raise ValueError(f"render_chunk must be a positive integer or None (the kernel is "
                             f"render_kernel), got {c!r}.")


@struct.dataclass
class Task:
    """One episode on the device (see `envs.env.tasks_from_dataset`)."""

    fields: dict  # model fields, render fields, obj_valid, obj_half, open_valid, open_qmax, ...
    goal_qpos: jax.Array
    start_qpos: jax.Array
    agent_start: jax.Array  # (3,) int32 lattice i, j, heading
    open_toggle: jax.Array  # (O,) the openness (qpos units) OPEN_CLOSE toggles to from the start


@struct.dataclass
class Observation:
    """What the agent sees after an action (docs/CONVENTIONS.md), and nothing else."""

    rgb: jax.Array  # (H, W, 3) uint8
    depth: jax.Array  # (H, W) float32 metres along the optical axis
    pose: jax.Array  # (5,) float32 camera x, y, z, yaw, pitch
    action_success: jax.Array  # () bool, whether the last action succeeded
    holding: jax.Array  # () bool, whether an object is in the hand


@struct.dataclass
class SimFrame:
    """The simulator's cache of an observation's frame (never shown to the agent)."""

    geom_id: jax.Array  # (H, W) int32 geom hit by each pixel's ray (-1: none)
    geom_xpos: jax.Array  # (ngeom, 3) the kinematics of the observed configuration: the next
    geom_xmat: jax.Array  # (ngeom, 3, 3) step's collision and interaction tests reuse them


@struct.dataclass
class State:
    task: Task
    qpos: jax.Array  # (nq,)
    xy: jax.Array  # (2,) agent position
    heading: jax.Array  # () int32, 0..3 (multiples of 90 deg)
    pitch: jax.Array  # () int32, -2..1 (multiples of 30 deg)
    stage: jax.Array  # () int32
    held: jax.Array  # () int32, object slot or -1
    broken: jax.Array  # (N,) bool, objects broken by a fall (energy 1, no longer pickupable)
    steps: jax.Array  # () int32
    done: jax.Array  # () bool
    success: jax.Array  # () bool, whether the last action succeeded (True after a reset)
    # the observation of this qpos and pose and the simulator's cache of its frame (reset and
    # step render them, or `observed`; step reuses the cached kinematics), so a state whose
    # qpos is replaced by hand is observed again before a step; None for a state made with
    # observe_now=False
    obs: Observation | None
    sim: SimFrame | None


@functools.lru_cache(maxsize=None)
def _static(family: str):
    lay, geom_obj, geom_open = rules.slot_maps(family)
    blockers = np.concatenate([lay.walls, lay.boxes, lay.openable_geoms, lay.obj_collision])
    return {"lay": lay, "geom_obj": geom_obj, "geom_open": geom_open, "blockers": blockers,
            "mx": mjx_model.template(family), "park": rules.park_positions(family),
            "breakable": rules.breakable_families()}


def pose_of(xy, heading, pitch) -> jax.Array:
    """(x, y, z, yaw, pitch) of the camera."""
    return jnp.array([xy[0], xy[1], CAMERA_HEIGHT, heading * (jnp.pi / 2),
                      pitch * (jnp.pi / 6)], jnp.float32)


def geom_object_slots(family: str) -> np.ndarray:
    """(ngeom,) the object slot each geom of the family's template belongs to (-1: none)."""
    return _static(family)["geom_obj"]


def kinematics(cfg: EnvConfig, fields, qpos):
    """(geom_xpos (ngeom, 3), geom_xmat (ngeom, 3, 3)) of configuration `qpos`."""
    st = _static(cfg.family)
    xpos, xmat, _ = mjx_model.kinematics(st["mx"], fields, qpos)
    return xpos, xmat


def _observe(cfg: EnvConfig, state: State, success) -> tuple[Observation, SimFrame]:
    f = state.task.fields
    pose = pose_of(state.xy, state.heading, state.pitch)
    if cfg.renderer == "ref":
        st = _static(cfg.family)
        m = mjx_model.with_fields(st["mx"], f)
        d = mjx.kinematics(m, mjx.make_data(m).replace(qpos=state.qpos))
        xpos, xmat = d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3)
        table = observe.room_table(cfg.family, f)
        frame = render_ref(st["mx"], d, pose, cfg.camera, geom_size=f["geom_size"],
                           geom_rgba=f["geom_rgba"], active=table.active)
        frame["rgb"] = jnp.zeros(frame["depth"].shape + (3,), jnp.uint8)
    else:
        xpos, xmat = kinematics(cfg, f, state.qpos)
        table = observe.room_table(cfg.family, f, cfg.render_capacity)
        frame = observe.render(xpos, xmat, table, pose, cfg.camera, kernel=cfg.render_kernel,
                               chunk=cfg.render_chunk)
    obs = Observation(rgb=frame["rgb"], depth=frame["depth"], pose=pose,
                      action_success=jnp.asarray(success, bool), holding=state.held >= 0)
    return obs, SimFrame(geom_id=frame["geom_id"], geom_xpos=xpos, geom_xmat=xmat)


def observed(cfg: EnvConfig, state: State) -> State:
    """`state` with its observation rendered (of its qpos, pose and last action's success)."""
    obs, sim = _observe(cfg, state, state.success)
    return state.replace(obs=obs, sim=sim)


def reset(cfg: EnvConfig, task: Task, stage, observe_now: bool = True) -> State:
    """The start of a stage: walkthrough = goal configuration, unshuffle = shuffled one.

    `observe_now` (static): False leaves `obs` and `sim` None for a loop that calls `observed` at the
    top of its body (one render in its program instead of one here and one in `step`)."""
    lay = _static(cfg.family)["lay"]
    stage = jnp.asarray(stage, jnp.int32)
    qpos = jnp.where(stage == WALKTHROUGH, task.goal_qpos, task.start_qpos)
    s = State(task=task, qpos=qpos, xy=task.agent_start[:2].astype(jnp.float32) * 0.25,
              heading=task.agent_start[2].astype(jnp.int32), pitch=jnp.int32(0), stage=stage,
              held=jnp.int32(-1), broken=jnp.zeros(lay.cap.objects, bool), steps=jnp.int32(0), done=jnp.bool_(False), success=jnp.bool_(True), obs=None,
              sim=None)
    return observed(cfg, s) if observe_now else s


def _blocked(cfg: EnvConfig, state: State, xy, kin=None) -> jax.Array:
    """Whether the agent's disc at `xy` overlaps blocking geometry in its height band.

    Every blocker is a box. One that stands upright (a local axis within `UPRIGHT_DEG` of the
    vertical: walls, furniture, openables, objects at rest) blocks with its own footprint,
    the rectangle of its two horizontal axes, whatever its heading; a tilted one with its
    axis-aligned bounding box (its footprint's bounding rectangle). `kin` is
    `(geom_xpos, geom_xmat)` of `state.qpos` when the caller has it already.
    """
    st = _static(cfg.family)
    f = state.task.fields
    xpos, xmat = kinematics(cfg, f, state.qpos) if kin is None else kin
    g = jnp.asarray(st["blockers"])
    size = f["geom_size"][g]
    rot = xmat[g]  # columns: the box's axes in the world
    half = jnp.einsum("gij,gj->gi", jnp.abs(rot), size, precision="highest")
    lo, hi = xpos[g] - half, xpos[g] + half
    live = f["geom_rgba"][g, 3] > 0
    lay = st["lay"]
    n_static = len(lay.walls) + len(lay.boxes) + lay.num_openables
    obj_live = f["obj_valid"] & (jnp.arange(lay.cap.objects) != state.held)
    live = live.at[n_static:].set(obj_live)
    band = (hi[:, 2] > BAND[0]) & (lo[:, 2] < BAND[1])
    d = jnp.maximum(jnp.maximum(lo[:, :2] - xy, 0.0), xy - hi[:, :2])
    aabb2 = jnp.sum(d * d, -1)
    # upright: the vertical axis projects to (almost) nothing, so the distance to the box's
    # footprint is the excess of |xy - centre| along each axis over its half size
    upright = jnp.max(jnp.abs(rot[:, 2, :]), -1) >= np.cos(np.deg2rad(UPRIGHT_DEG))
    loc = jnp.einsum("gi,gij->gj", xy - xpos[g, :2], rot[:, :2, :], precision="highest")
    e = jnp.maximum(jnp.abs(loc) - size, 0.0)
    dist2 = jnp.where(upright, jnp.sum(e * e, -1), aabb2)
    return jnp.any(live & band & (dist2 < AGENT_RADIUS ** 2))


def _visible_slots(geom_id, geom_map, n):
    """(n,) bool: slot k owns some pixel of the frame."""
    slot = jnp.asarray(geom_map)[jnp.maximum(geom_id.reshape(-1), 0)]
    slot = jnp.where(geom_id.reshape(-1) >= 0, slot, -1)
    return jnp.zeros(n + 1, bool).at[jnp.where(slot >= 0, slot, n)].set(True)[:n]


def _interact(cfg: EnvConfig, state: State, action, point, interact, xpos, xmat):
    """PICKUP, DROP and OPEN_CLOSE of one step, by the rules of `envs.interaction`:
    (qpos, held, broken, ok)."""
    st = _static(cfg.family)
    lay, fam = st["lay"], cfg.family
    f = state.task.fields
    table = observe.room_table(fam, f, cfg.render_capacity)
    pose = pose_of(state.xy, state.heading, state.pitch)
    h = jnp.maximum(state.held, 0)
    goal_pos, goal_quat = truth.object_poses(lay, state.task.goal_qpos)
    gp = goal_pos[h]
    # every sight ray of the step in one cast: objects, openables and the held object's goal
    targets, owner, slack = rules.sight_targets(fam, f, state.qpos, xpos)
    g_t, g_o, g_s = rules.goal_ray(gp, f["obj_half"][h])
    all_t = jnp.concatenate([targets, g_t])
    sight = rules.in_sight(xpos, xmat, table, pose[:3], all_t, jnp.concatenate([owner, g_o]),
                           jnp.concatenate([slack, g_s]), fam, chunk=cfg.ray_chunk)
    frame = rules.in_frame(pose, all_t, cfg.camera.fovy_deg)
    seen_obj, seen_open = rules.seen_slots(fam, sight[:-1], frame[:-1])
    # ... or some pixel of the current frame shows it
    gid = state.sim.geom_id
    seen_obj = seen_obj | _visible_slots(gid, st["geom_obj"], lay.cap.objects)
    seen_open = seen_open | _visible_slots(gid, st["geom_open"], lay.num_openables)
    adr = jnp.asarray(lay.obj_qpos)

    # PICKUP: the seen, reachable, unbroken object nearest the point goes into the hand
    any_pick, pick = rules.pickup_choice(fam, f, state.qpos, state.xy, point,
                                         seen_obj & ~state.broken)
    pick_ok = interact & (action == A.PICKUP) & (state.held < 0) & any_pick
    park_q = jnp.concatenate([jnp.asarray(st["park"])[pick], rules.held_quat(state.heading)])
    qpos = jnp.where(pick_ok, state.qpos.at[adr[pick] + jnp.arange(7)].set(park_q), state.qpos)
    held = jnp.where(pick_ok, pick, state.held)

    # DROP: RoomR's snap to the goal pose; else the object falls from the hand (and the
    # action fails, as RoomR's drop_held_object_with_snap does), breaking if it is fragile
    # and lands hard enough
    snap = rules.snap_ok(pose, point, gp, sight[-1], cfg.camera.fovy_deg)
    quat = rules.held_quat(state.heading)
    half = f["obj_half"][h]
    hand = rules.hand_position(xpos, xmat, table, pose, half, quat, chunk=cfg.ray_chunk)
    fallen, fall = rules.fall_rest(xpos, xmat, table, hand, quat, half, chunk=cfg.ray_chunk)
    drop = interact & (action == A.DROP) & (state.held >= 0)
    dropped_q = jnp.where(snap, jnp.concatenate([gp, goal_quat[h]]), fallen)
    qpos = jnp.where(drop, qpos.at[adr[h] + jnp.arange(7)].set(dropped_q), qpos)
    held = jnp.where(drop, -1, held)
    mass = f["body_mass"][jnp.asarray(lay.obj_bodies)[h]]
    broke = drop & ~snap & rules.breaks(f["obj_family"][h], mass, fall,
                                        jnp.asarray(st["breakable"]))
    broken = state.broken.at[h].set(state.broken[h] | broke)

    # OPEN_CLOSE: RoomR 2023's toggle of the seen, reachable openable nearest the point
    any_open, k = rules.open_choice(fam, f, xpos, xmat, state.xy, point, seen_open)
    oq = jnp.asarray(lay.openable_qpos)[k]
    target = rules.open_target(state.qpos[oq], state.task.open_toggle[k],
                               state.task.start_qpos[oq])
    open_ok = interact & (action == A.OPEN_CLOSE) & any_open
    qpos = jnp.where(open_ok, qpos.at[oq].set(target), qpos)

    return qpos, held, broken, pick_ok | (drop & snap) | open_ok


def step(cfg: EnvConfig, state: State, action, point, interactions: bool = True,
         observe_now: bool = True, move_offset=None) -> State:
    """Applies one action (int id, (3,) world point) to one room.

    `interactions` (static): False for a stage whose agent only navigates (the walkthrough,
    the unshuffle's retrace): PICKUP, DROP and OPEN_CLOSE then fail as they do outside the
    unshuffle stage, and the step's program has no visibility or drop ray casts.
    `observe_now` (static): False returns the state unobserved (`obs` and `sim` None; see `reset`).
    `move_offset`: (2,) where a move lands relative to its lattice cell (`envs.sensors`'s
    `move_noise`; the cell itself when that spot is blocked), or None: on the cell."""
    action = jnp.asarray(action, jnp.int32)
    point = jnp.asarray(point, jnp.float32)
    active = ~state.done
    interact = active & (state.stage == UNSHUFFLE)
    yaw = state.heading * (jnp.pi / 2)
    if state.sim is None:
        raise ValueError("env.step needs an observed state; a state made with "
                         "observe_now=False gets its observation from env.observed(cfg, state).")
    # the kinematics of state.qpos (collision and interactions), from its observation
    xpos, xmat = state.sim.geom_xpos, state.sim.geom_xmat

    # Navigation.
    ahead = state.xy + STEP * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    ahead = jnp.round(ahead / STEP) * STEP
    move_ok = active & (action == A.MOVE_AHEAD) & ~_blocked(cfg, state, ahead, (xpos, xmat))
    landing = ahead
    if move_offset is not None:
        landing = ahead + jnp.asarray(move_offset, jnp.float32)
        landing = jnp.where(_blocked(cfg, state, landing, (xpos, xmat)), ahead, landing)
    xy = jnp.where(move_ok, landing, state.xy)
    turn = jnp.where(action == A.ROTATE_LEFT, 1, jnp.where(action == A.ROTATE_RIGHT, -1, 0))
    heading = jnp.where(active, (state.heading + turn) % 4, state.heading)
    look = jnp.where(action == A.LOOK_UP, 1, jnp.where(action == A.LOOK_DOWN, -1, 0))
    new_pitch = state.pitch + look
    look_ok = active & (look != 0) & (new_pitch >= PITCH_MIN) & (new_pitch <= PITCH_MAX)
    pitch = jnp.where(look_ok, new_pitch, state.pitch)

    if interactions:
        qpos, held, broken, handled = _interact(cfg, state, action, point, interact,
                                                           xpos, xmat)
    else:  # a navigation-only stage: no visibility or drop rays in its program
        qpos, held, broken = state.qpos, state.held, state.broken
        handled = jnp.bool_(False)

    done_now = active & (action == A.DONE)
    valid_action = (action >= 0) & (action < A.NUM_ACTIONS)
    success = valid_action & (move_ok | ((action == A.ROTATE_LEFT) | (action == A.ROTATE_RIGHT))
                              & active | look_ok | handled | done_now)
    heading = jnp.where(valid_action, heading, state.heading)
    new = state.replace(qpos=qpos, xy=xy, heading=heading, pitch=pitch, held=held,
                        broken=broken,
                        steps=state.steps + active.astype(jnp.int32),
                        done=state.done | done_now, success=success)
    return observed(cfg, new) if observe_now else new.replace(obs=None, sim=None)


def tasks_from_dataset(arrays: dict, rows) -> Task:
    """A batch of device Tasks (leading axis) for dataset rows `rows`."""
    rows = np.asarray(rows)
    s = arrays["scene_index"][rows]
    fields = observe.device_fields({k: arrays[k][s] for k in observe.RENDER_FIELDS
                                    + mjx_model.MODEL_FIELDS})
    for k in ("obj_valid", "open_valid"):
        fields[k] = jnp.asarray(arrays[k][s].astype(bool))
    for k in ("obj_half", "open_qmax", "room_rects"):
        fields[k] = jnp.asarray(arrays[k][s], jnp.float32)
    fields["reachable"] = jnp.asarray(arrays["reachable"][s].astype(bool))
    fields["nav_budget"] = jnp.asarray(arrays["nav_budget"][rows], jnp.int32)
    fields["explore_budget"] = jnp.asarray(arrays["explore_budget"][rows], jnp.int32)
    fields["obj_family"] = jnp.asarray(arrays["obj_family"][s], jnp.int32)
    toggle = arrays["open_toggle"][rows] * arrays["open_qmax"][s]  # openness -> qpos units
    return Task(fields=fields, goal_qpos=jnp.asarray(arrays["goal_qpos"][s], jnp.float32),
                start_qpos=jnp.asarray(arrays["start_qpos"][rows], jnp.float32),
                agent_start=jnp.asarray(arrays["agent_start"][rows], jnp.int32),
                open_toggle=jnp.asarray(toggle, jnp.float32))


def two_phase(cfg: EnvConfig, task: Task) -> tuple[State, State]:
    """The walkthrough and unshuffle start states of one task (same start pose)."""
    return reset(cfg, task, WALKTHROUGH), reset(cfg, task, UNSHUFFLE)


def hand_pose(cfg: EnvConfig, state: State) -> jax.Array:
    """(7,) position and orientation of the object in the hand (`envs.interaction.hand_position`;
    meaningful while `state.held >= 0`). Held objects are not drawn: the frame shows the room."""
    f = state.task.fields
    xpos, xmat = kinematics(cfg, f, state.qpos)
    table = observe.room_table(cfg.family, f, cfg.render_capacity)
    half = f["obj_half"][jnp.maximum(state.held, 0)]
    quat = rules.held_quat(state.heading)
    p = rules.hand_position(xpos, xmat, table, pose_of(state.xy, state.heading, state.pitch),
                            half, quat, chunk=cfg.ray_chunk)
    return jnp.concatenate([p, quat])


def final_metric_states(cfg: EnvConfig, state: State) -> dict:
    """The metrics' dict at the end of an episode: an object still held is scored at its pose
    in the hand (`hand_pose`), as RoomR scores the pose AI2-THOR reports for it; a broken
    object has energy 1 (RoomR's `broken`)."""
    lay = _static(cfg.family)["lay"]
    adr = jnp.asarray(lay.obj_qpos)[jnp.maximum(state.held, 0)] + jnp.arange(7)
    qpos = jnp.where(state.held >= 0, state.qpos.at[adr].set(hand_pose(cfg, state)), state.qpos)
    return truth.metric_state(lay, state.task.fields, qpos, broken=state.broken)


def settle_state(cfg: EnvConfig, state: State, steps: int = 300) -> State:
    """The room after `steps` of physics (batched `mjx.step`; vmap over rooms), every object
    free but the one in the hand: a fallen object tips or slides and can knock others off a
    surface, as RoomR's physics moves them. Drawers and doors hold their openness. When the
    room does not come to rest validly (`envs.physics.settle`) it is left as it was.

    The episode program calls this once, at the end of the unshuffle stage.
    """
    from envs import physics

    st = _static(cfg.family)
    active = state.task.fields["obj_valid"] & (jnp.arange(st["lay"].cap.objects) != state.held)
    q, ok, _ = physics.settle(cfg.family, st["mx"], state.task.fields, state.qpos, active, steps)
    return state.replace(qpos=jnp.where(ok, q, state.qpos))


def batched(cfg: EnvConfig):
    """(reset, step) jitted and vmapped over rooms."""
    r = jax.jit(jax.vmap(functools.partial(reset, cfg), in_axes=(0, 0)))
    s = jax.jit(jax.vmap(functools.partial(step, cfg)))
    return r, s
