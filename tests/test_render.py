"""Ray caster tests: fast path (envs.render) and mjx.ray path (envs.render_ref) vs C mj_ray."""

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from envs.quiet_mjx import mjx

from envs.camera import CameraConfig, backproject, camera_rotation, ray_directions_world
from envs.render import geom_table_from_model, raycast, render, render_batch
from envs.render_ref import render_ref, render_ref_batch

RES = 24
CFG = CameraConfig(resolution=RES)

ROOM = """
<mujoco>
  <asset><material name="unused"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.6 0.6 0.6 1"/>
    <geom name="wall_px" type="box" pos="4 0 1.5" size="0.05 4 1.5" rgba="0.8 0.7 0.6 1"/>
    <geom name="wall_py" type="box" pos="0 4 1.5" size="4 0.05 1.5" rgba="0.7 0.8 0.6 1"/>
    <geom name="wall_ny" type="box" pos="0 -4 1.5" size="4 0.05 1.5" rgba="0.6 0.7 0.8 1"/>
    <geom name="rotbox" type="box" pos="2.5 0.6 1.2" size="0.4 0.3 0.25" euler="20 35 50"
          rgba="1 1 1 1"/>
    <geom name="floorbox" type="box" pos="2 -1.5 0.3" size="0.5 0.4 0.3" euler="0 0 30"
          rgba="0.9 0.2 0.2 1"/>
    <geom name="sphere1" type="sphere" pos="2.2 -0.5 1.6" size="0.3" rgba="0.2 0.9 0.2 1"/>
    <geom name="sphere2" type="sphere" pos="-1.5 2.5 1.0" size="0.5" rgba="0.2 0.2 0.9 1"/>
    <geom name="cap_up" type="capsule" pos="1.5 2 0.8" size="0.2 0.5" rgba="0.9 0.9 0.2 1"/>
    <geom name="cap_flat" type="capsule" pos="3 -2.5 1.4" size="0.15 0.6" euler="90 0 0"
          rgba="0.2 0.9 0.9 1"/>
    <geom name="cap_tilt" type="capsule" fromto="-2 -2 0.3 -1.2 -2.8 1.6" size="0.2"
          rgba="0.9 0.2 0.9 1"/>
    <geom name="patch" type="plane" pos="-2.5 0 0.01" size="0.6 0.8 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="ghost" type="box" pos="1 0 1.5" size="0.2 0.2 0.2" rgba="1 0 0 0"/>
    <geom name="parked" type="box" pos="1.2 0.4 1.3" size="0.15 0.15 0.15" rgba="0 1 0 1"/>
    <body name="door" pos="-3 -1 0">
      <joint name="hinge" type="hinge" axis="0 0 1"/>
      <geom name="door" type="box" pos="0 0.5 1" size="0.03 0.5 1" rgba="0.5 0.3 0.1 1"/>
    </body>
    <body name="drawer" pos="3.4 1.8 0.5">
      <joint name="slide" type="slide" axis="1 0 0"/>
      <geom name="drawer" type="box" size="0.3 0.4 0.15" euler="0 0 10" rgba="0.4 0.4 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
"""
POSES = np.array([
    [0.0, 0.0, 1.5, 0.0, 0.0],
    [0.0, 0.0, 1.5, math.pi / 2, -math.pi / 6],
    [0.5, -0.5, 1.5, -2.0, 0.3],
    [1.0, 1.0, 1.5, math.pi, -math.pi / 3],
    [-1.0, 0.5, 1.5, -math.pi / 2, -0.2],
    [0.0, -1.0, 1.5, math.pi, 0.0],  # the door
    [1.5, 1.8, 1.5, 0.0, -0.5],  # the drawer
], np.float32)
QPOS = [np.array([0.0, 0.0]), np.array([0.8, -0.3])]  # (hinge, slide)

_MODEL = mujoco.MjModel.from_xml_string(ROOM)
GID = {mujoco.mj_id2name(_MODEL, mujoco.mjtObj.mjOBJ_GEOM, i): i for i in range(_MODEL.ngeom)}
ACTIVE = np.ones(_MODEL.ngeom, bool)
ACTIVE[GID["parked"]] = False
_fast = jax.jit(render)


def _model_for_c():
    """C model where the parked geom is hidden the way mj_ray hides geoms: alpha 0."""
    m = mujoco.MjModel.from_xml_string(ROOM)
    m.geom_rgba[GID["parked"], 3] = 0.0
    return m


def _dirs_np(pose, res, fovy=90.0):
    """Independent float64 implementation of CONVENTIONS.md's pixel rays, (H, W, 3)."""
    yaw, pitch = float(pose[3]), float(pose[4])
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw),
                  math.sin(pitch)])
    r = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    u = np.cross(r, f)
    fpx = (res / 2) / math.tan(math.radians(fovy) / 2)
    jj, ii = np.meshgrid(np.arange(res) + 0.5 - res / 2, np.arange(res) + 0.5 - res / 2)
    d = jj[..., None] * r - ii[..., None] * u + fpx * f  # R @ (j', -i', -f_px), R=[r|u|-f]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _mj_ray_image(m, d, pose, res, max_range=20.0):
    """Depth and geom id by looping C mj_ray over pixels."""
    dirs = _dirs_np(pose, res)
    depth = np.full((res, res), max_range)
    ids = np.full((res, res), -1, np.int32)
    gid = np.zeros(1, np.int32)
    pnt = np.asarray(pose[:3], np.float64)
    for i in range(res):
        for j in range(res):
            t = mujoco.mj_ray(m, d, pnt, dirs[i, j], None, 1, -1, gid)
            if gid[0] >= 0 and 0 <= t <= max_range:
                depth[i, j], ids[i, j] = t, gid[0]
    return depth, ids


def _edges(ids):
    """Pixels whose 3x3 neighbourhood in the id image holds more than one id."""
    p = np.pad(ids, 1, mode="edge")
    h, w = ids.shape
    win = np.stack([p[a:a + h, b:b + w] for a in range(3) for b in range(3)])
    return (win != win[4]).any(0)


def _forward(m, qpos):
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    return d


@pytest.fixture(scope="module")
def scene():
    m_c = _model_for_c()
    mx = mjx.put_model(_MODEL)
    table = geom_table_from_model(_MODEL, active=ACTIVE)
    ref = jax.jit(lambda dx, p, a: render_ref(mx, dx, p, CFG, active=a))
    return m_c, mx, table, ref


_raycast = jax.jit(raycast, static_argnames="chunk")
_render = jax.jit(render, static_argnames=("kernel", "chunk", "tiles"))
SEARCHES = [1, None]  # one candidate per scan step (default), a whole type at once
# the frame's searches: the scan kernel's, and the experimental Pallas kernel (interpret mode
# here)
GRID_SEARCHES = [{"chunk": c} for c in SEARCHES] + [{"kernel": "pallas"}]
GRID_IDS = ["scan-1", "scan-none", "pallas"]


@pytest.mark.parametrize("chunk", SEARCHES)
@pytest.mark.parametrize("gtype", ["box", "sphere", "capsule", "plane"])
def test_random_primitives_match_mj_ray(gtype, chunk):
    """Random sizes, poses and rays (origins inside geoms too) against C mj_ray, one geom."""
    rng = np.random.default_rng(len(gtype))
    for _ in range(6):
        size = rng.uniform(0.1, 1.0, 3)
        if gtype == "plane":
            size[:2] *= rng.integers(0, 2)  # infinite (0) or finite rectangle
        quat = rng.normal(size=4)
        xml = (f'<mujoco><asset><material name="m"/></asset><worldbody><geom type="{gtype}" '
               f'size="{size[0]} {size[1]} {size[2]}" pos="0.3 -0.2 0.5" '
               f'quat="{quat[0]} {quat[1]} {quat[2]} {quat[3]}"/></worldbody></mujoco>')
        m = mujoco.MjModel.from_xml_string(xml)
        d = _forward(m, np.zeros(0))
        origin = d.geom_xpos[0] + rng.normal(size=3) * rng.choice([0.1, 2.0])
        dirs = rng.normal(size=(64, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        dist, ids = _raycast(d.geom_xpos, d.geom_xmat, geom_table_from_model(m),
                             jnp.asarray(origin, jnp.float32), jnp.asarray(dirs, jnp.float32),
                             chunk=chunk)
        gid = np.zeros(1, np.int32)
        want = np.array([mujoco.mj_ray(m, d, origin, v, None, 1, -1, gid) for v in dirs])
        hit = want >= 0
        np.testing.assert_array_equal(np.asarray(ids), np.where(hit, 0, -1))
        np.testing.assert_allclose(np.asarray(dist)[hit], want[hit], atol=1e-4, rtol=1e-5)
        assert np.isinf(np.asarray(dist)[~hit]).all()


def test_camera_conventions():
    dirs, origin = ray_directions_world(jnp.array([1.0, 2.0, 1.5, 0.0, 0.0]), CFG)
    dirs = np.asarray(dirs)
    c = RES // 2
    centre = dirs[c - 1:c + 1, c - 1:c + 1].reshape(-1, 3).mean(0)
    np.testing.assert_allclose(centre / np.linalg.norm(centre), [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(origin, [1, 2, 1.5])
    assert dirs[0, c, 2] > 0 > dirs[-1, c, 2]  # top row looks up
    assert dirs[c, -1, 1] < 0 < dirs[c, 0, 1]  # right of +x is -y
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)
    for pose in POSES:
        np.testing.assert_allclose(ray_directions_world(pose, CFG)[0], _dirs_np(pose, RES),
                                   atol=1e-6)
        rot = np.asarray(camera_rotation(pose))
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-6)
    d2 = np.asarray(ray_directions_world(jnp.array([0, 0, 1.5, math.pi / 2, 0.5]), CFG)[0])
    centre = d2[c - 1:c + 1, c - 1:c + 1].reshape(-1, 3).mean(0)
    centre /= np.linalg.norm(centre)
    np.testing.assert_allclose(centre, [0, math.cos(0.5), math.sin(0.5)], atol=1e-6)


def test_wall_depth_and_backprojection(scene):
    m_c, _, table, _ = scene
    d = _forward(m_c, QPOS[0])
    pose = jnp.array([0.0, 0.0, 1.5, 0.0, 0.0])
    out = _fast(d.geom_xpos, d.geom_xmat, table, pose, CFG)
    wall = np.asarray(out["geom_id"]) == GID["wall_px"]
    assert wall.sum() > 20
    dirs = _dirs_np(pose, RES)
    np.testing.assert_allclose(np.asarray(out["depth"])[wall], 3.95 / dirs[wall][:, 0],
                               atol=1e-4)
    pts = np.asarray(backproject(out["depth"], pose, CFG))
    np.testing.assert_allclose(pts[wall][:, 0], 3.95, atol=1e-4)


@pytest.mark.parametrize("qpos", QPOS, ids=["closed", "open"])
@pytest.mark.parametrize("search", GRID_SEARCHES, ids=GRID_IDS)
def test_depth_matches_mj_ray(scene, qpos, search):
    m_c, _, table, ref = scene
    d = _forward(m_c, qpos)
    dx = mjx.put_data(_MODEL, d)
    hidden = {GID["ghost"], GID["parked"]}
    seen = set()
    for pose in POSES:
        depth_c, ids_c = _mj_ray_image(m_c, d, pose, RES)
        off = ~_edges(ids_c)
        assert off.mean() > 0.6
        seen |= set(np.unique(ids_c).tolist())
        fast = _render(d.geom_xpos, d.geom_xmat, table, jnp.asarray(pose), CFG, **search)
        slow = ref(dx, jnp.asarray(pose), jnp.asarray(ACTIVE))
        for out in (fast, slow):
            depth, ids = np.asarray(out["depth"]), np.asarray(out["geom_id"])
            assert np.isfinite(depth).all() and (depth > 0).all()
            np.testing.assert_array_equal(ids[off], ids_c[off])
            np.testing.assert_allclose(depth[off], depth_c[off], atol=1e-4)
            assert (ids == ids_c).mean() >= 0.99
            assert (depth[ids == -1] == CFG.max_range).all()
            assert not hidden & set(np.unique(ids).tolist())
    assert len(seen - {-1}) >= 12  # the views cover most geoms, misses included
    assert -1 in seen and {GID["door"], GID["drawer"]} <= seen
    # The joints matter: the door and drawer views change with the other joint positions.
    other = _forward(m_c, QPOS[1] if qpos is QPOS[0] else QPOS[0])
    for pose in POSES[-2:]:
        assert (_mj_ray_image(m_c, other, pose, RES)[1] != _mj_ray_image(m_c, d, pose, RES)[1]).any()


def test_hidden_geoms_are_in_view():
    """The alpha-0 and parked geoms would be seen if they were visible (the test above bites)."""
    m = mujoco.MjModel.from_xml_string(ROOM)
    m.geom_rgba[[GID["ghost"], GID["parked"]], 3] = 1.0
    _, ids = _mj_ray_image(m, _forward(m, QPOS[0]), POSES[0], RES)
    assert (ids == GID["ghost"]).sum() > 10 and (ids == GID["parked"]).sum() > 5


def test_geoms_with_materials():
    """Every geom with a material (as the room template does): parking goes through active.

    C mj_ray then tests the material's alpha, not the geom's: the alpha-0 ghost is hit.
    render_ref(active=...) detaches the material of inactive geoms, so parked geoms vanish.
    """
    xml = ROOM.replace('<material name="unused"/>', '<material name="mat" rgba="1 1 1 1"/>')
    xml = xml.replace("<geom ", '<geom material="mat" ')
    m = mujoco.MjModel.from_xml_string(xml)
    d = _forward(m, QPOS[0])
    _, ids = _mj_ray_image(m, d, POSES[0], RES)
    assert (ids == GID["ghost"]).sum() > 10 and (ids == GID["parked"]).sum() > 5
    m_c = mujoco.MjModel.from_xml_string(xml)
    m_c.geom_matid[GID["parked"]], m_c.geom_rgba[GID["parked"], 3] = -1, 0.0
    depth_c, ids_c = _mj_ray_image(m_c, d, POSES[0], RES)
    mx = mjx.put_model(m)
    ref = jax.jit(lambda dx, p, a: render_ref(mx, dx, p, CFG, active=a))(
        mjx.put_data(m, d), jnp.asarray(POSES[0]), jnp.asarray(ACTIVE))
    np.testing.assert_array_equal(np.asarray(ref["geom_id"]), ids_c)
    np.testing.assert_allclose(np.asarray(ref["depth"]), depth_c, atol=1e-4)
    # Fast path: MuJoCo's visual colour (a non-default geom rgba overrides the material), so
    # the ghost keeps alpha 0 and stays invisible; elsewhere it agrees with mj_ray.
    table = geom_table_from_model(m, active=ACTIVE)
    np.testing.assert_allclose(table.rgba, m.geom_rgba)
    out = _fast(d.geom_xpos, d.geom_xmat, table, jnp.asarray(POSES[0]), CFG)
    fast_ids = np.asarray(out["geom_id"])
    assert not (fast_ids == GID["ghost"]).any() and not (fast_ids == GID["parked"]).any()
    m_c.geom_matid[GID["ghost"]] = -1
    _, ids_c2 = _mj_ray_image(m_c, d, POSES[0], RES)
    off = ~_edges(ids_c2)
    np.testing.assert_array_equal(fast_ids[off], ids_c2[off])
    # A geom left at the default rgba takes its material's colour.
    m2 = mujoco.MjModel.from_xml_string(
        '<mujoco><asset><material name="m" rgba="0.1 0.2 0.3 1"/></asset><worldbody>'
        '<geom type="sphere" size="1" material="m"/><geom type="sphere" size="1"/>'
        "</worldbody></mujoco>")
    np.testing.assert_allclose(geom_table_from_model(m2).rgba,
                               [[0.1, 0.2, 0.3, 1.0], [0.5, 0.5, 0.5, 1.0]], atol=1e-7)


@pytest.mark.parametrize("search", GRID_SEARCHES, ids=GRID_IDS)
def test_rays_from_inside_geoms(scene, search):
    """mj_ray semantics: inside a box/sphere/capsule the far side is hit; planes one-sided."""
    m_c, _, table, _ = scene
    d = _forward(m_c, QPOS[0])
    inside = [
        ([2.5, 0.6, 1.2, 0.3, 0.2], "rotbox"),
        ([-1.5, 2.5, 1.0, 1.0, -0.4], "sphere2"),
        ([1.5, 2.0, 1.0, 0.0, 0.9], "cap_up"),
    ]
    for pose, name in inside:
        depth_c, ids_c = _mj_ray_image(m_c, d, pose, RES)
        assert (ids_c == GID[name]).all()
        out = _render(d.geom_xpos, d.geom_xmat, table, jnp.asarray(pose, jnp.float32), CFG,
                      **search)
        np.testing.assert_array_equal(np.asarray(out["geom_id"]), ids_c)
        np.testing.assert_allclose(np.asarray(out["depth"]), depth_c, atol=1e-4)
    # Centre of sphere2 (radius 0.5): every ray exits at 0.5.
    out = _render(d.geom_xpos, d.geom_xmat, table, jnp.array([-1.5, 2.5, 1.0, 0.7, 0.1]), CFG,
                  **search)
    np.testing.assert_allclose(np.asarray(out["depth"]), 0.5, atol=1e-5)
    # Below the floor looking up: the plane is one-sided, the ceiling-less room is a miss.
    below = jnp.array([-3.5, 3.5, -1.0, 0.0, math.pi / 2 - 0.3])
    depth_c, ids_c = _mj_ray_image(m_c, d, np.asarray(below), RES)
    out = _render(d.geom_xpos, d.geom_xmat, table, below, CFG, **search)
    assert not (ids_c == GID["floor"]).any()
    np.testing.assert_array_equal(np.asarray(out["geom_id"]), ids_c)


@pytest.mark.parametrize("search", [{"chunk": 4}, {"chunk": None}, {"kernel": "pallas"}],
                         ids=["scan-4", "scan-none", "pallas"])
def test_chunked_broadcast_matches_scan(scene, search):
    m_c, _, table, _ = scene
    d = _forward(m_c, QPOS[1])
    pose = jnp.asarray(POSES[0])
    a = _render(d.geom_xpos, d.geom_xmat, table, pose, CFG, **search)
    b = _fast(d.geom_xpos, d.geom_xmat, table, pose, CFG)
    np.testing.assert_array_equal(a["geom_id"], b["geom_id"])
    np.testing.assert_allclose(a["depth"], b["depth"], rtol=2e-6)  # a few float32 ulps


def test_kernel_settings_are_validated(scene):
    """The frame's kernel is its own setting: a bad name is refused in one sentence, by the
    env config and by the renderer; render_chunk is a chunk size only."""
    from envs import env as E

    with pytest.raises(ValueError) as e:
        E.EnvConfig(render_kernel="bogus")
    msg = str(e.value)
    assert msg == "render_kernel must be one of scan, pallas, pallas-shade, got 'bogus'."
    for chunk, got in (("pallas", "'pallas'"), (0, "0"), (True, "True")):  # not chunk sizes
        with pytest.raises(ValueError) as e:
            E.EnvConfig(render_chunk=chunk)
        assert str(e.value) == ("render_chunk must be a positive integer or None (the kernel "
                                f"is render_kernel), got {got}.")
    assert E.EnvConfig(render_kernel="pallas-shade", render_chunk=None).render_chunk is None
    m_c, _, table, _ = scene
    d = _forward(m_c, QPOS[0])
    with pytest.raises(ValueError, match="^kernel must be one of scan, pallas, pallas-shade, "
                       "got 'pallas-t8'.$"):
        render(d.geom_xpos, d.geom_xmat, table, jnp.asarray(POSES[0]), CFG, kernel="pallas-t8")


def test_empty_room_is_the_same_from_every_kernel(scene):
    """Nothing to hit (every geom parked): the Pallas kernels return the scan's frame."""
    m_c, _, table, _ = scene
    d = _forward(m_c, QPOS[0])
    parked = table.__class__(table.geom_type, table.size, table.rgba, table.texture,
                             jnp.zeros_like(table.active))
    # jitted: op by op, the interpreted Pallas kernels dispatch hundreds of small programs
    frames = [jax.jit(functools.partial(render, cfg=CFG, kernel=k))(
        d.geom_xpos, d.geom_xmat, parked, jnp.asarray(POSES[0]))
        for k in ("scan", "pallas", "pallas-shade")]
    assert (np.asarray(frames[0]["geom_id"]) == -1).all()
    for f in frames[1:]:
        assert set(f) == set(frames[0])
        for k, x in f.items():
            assert x.dtype == frames[0][k].dtype, k
            np.testing.assert_array_equal(np.asarray(x), np.asarray(frames[0][k]))


def test_bench_chunks_values_name_the_kernels():
    """`cavr bench render --chunks` values: scan chunk sizes or a Pallas kernel and tiling."""
    from envs.raycast_pallas import TileSpec
    from eval.bench.render import FastVariant, parse_variant

    assert parse_variant("1") == FastVariant("1", "scan", 1)
    assert parse_variant(" None") == FastVariant("None", "scan", None)
    assert parse_variant("pallas") == FastVariant("pallas", "pallas", 1, TileSpec(16, True))
    assert parse_variant("pallas-nocull").tiles == TileSpec(16, False)
    assert parse_variant("pallas-t8").tiles == TileSpec(8, True)
    assert parse_variant("PALLAS-SHADE").kernel == "pallas-shade"
    for bad in ("0", "-2", "x", "pallas-t4"):
        with pytest.raises(ValueError):
            parse_variant(bad)


def test_shading_differs_between_faces(scene):
    m_c, _, table, _ = scene
    d = _forward(m_c, QPOS[0])
    out = _fast(d.geom_xpos, d.geom_xmat, table, jnp.array([1.3, 1.6, 2.0, -0.6, -0.5]),
                CFG)
    box = np.asarray(out["geom_id"]) == GID["rotbox"]
    normals = np.round(np.asarray(out["normal"])[box], 3)
    rgb = np.asarray(out["rgb"])[box].astype(int)
    faces = {tuple(n) for n in normals}
    assert len(faces) >= 2
    colours = {tuple(rgb[(normals == n).all(1)][0]) for n in faces}
    assert len(colours) == len(faces)  # one colour per face, different faces differ
    rot = d.geom_xmat[GID["rotbox"]].reshape(3, 3)
    for n in faces:  # normals are the box's face axes
        assert np.isclose(np.abs(rot.T @ np.array(n)).max(), 1.0, atol=1e-2)


def test_texture_varies_on_face_and_moves_with_geom(scene):
    m_c, _, table, _ = scene
    d = _forward(m_c, QPOS[0])
    pose = jnp.array([0.0, 0.0, 1.5, 0.0, 0.0])
    w = GID["wall_px"]
    plain = _fast(d.geom_xpos, d.geom_xmat, table, pose, CFG)
    wall = np.asarray(plain["geom_id"]) == w
    assert len({tuple(c) for c in np.asarray(plain["rgb"])[wall]}) == 1
    for kind in (1, 2):  # checker, stripes
        tex = np.zeros((_MODEL.ngeom, 4), np.float32)
        tex[w] = (kind, 1.5, 0.6, 0.25)
        t2 = table.__class__(table.geom_type, table.size, table.rgba, jnp.asarray(tex),
                             table.active)
        out = _fast(d.geom_xpos, d.geom_xmat, t2, pose, CFG)
        np.testing.assert_array_equal(out["depth"], plain["depth"])
        assert len({tuple(c) for c in np.asarray(out["rgb"])[wall]}) == 2
        # Translate the world and the camera together: the pattern must follow.
        shift = np.array([0.37, -0.21, 0.13], np.float32)
        moved = _fast(d.geom_xpos + shift, d.geom_xmat, t2,
                      pose.at[:3].add(jnp.asarray(shift)), CFG)
        same = (np.asarray(moved["rgb"]) == np.asarray(out["rgb"])).all(-1)
        assert same.mean() >= 0.98


def test_batch_matches_single_with_one_trace(scene):
    _, mx, table, _ = scene
    cfg = CameraConfig(resolution=16)
    traces = []

    def counted(*args):
        traces.append(1)
        return render_batch(*args, cfg)

    fn = jax.jit(counted)
    m2 = mujoco.MjModel.from_xml_string(ROOM)
    datas, sizes, poses = [], [], []
    rng = np.random.default_rng(0)
    for b in range(4):
        m2.geom_size[:] = _MODEL.geom_size * rng.uniform(0.7, 1.3, (_MODEL.ngeom, 1))
        datas.append(_forward(m2, QPOS[b % 2]))
        sizes.append(np.array(m2.geom_size, np.float32))
        poses.append(POSES[b])
    xpos = np.stack([d.geom_xpos for d in datas]).astype(np.float32)
    xmat = np.stack([d.geom_xmat for d in datas]).astype(np.float32)
    sizes, poses = np.stack(sizes), np.stack(poses)
    for sl in (slice(0, 2), slice(2, 4)):
        tb = table.__class__(table.geom_type, jnp.asarray(sizes[sl]), table.rgba,
                             table.texture, table.active)
        out = fn(xpos[sl], xmat[sl], tb, jnp.asarray(poses[sl]))
        for k in range(2):
            t1 = table.__class__(table.geom_type, jnp.asarray(sizes[sl][k]), table.rgba,
                                 table.texture, table.active)
            one = _fast(xpos[sl][k], xmat[sl][k], t1, jnp.asarray(poses[sl][k]), cfg)
            np.testing.assert_array_equal(out["geom_id"][k], one["geom_id"])
            np.testing.assert_allclose(out["depth"][k], one["depth"], atol=1e-5)
            diff = np.abs(out["rgb"][k].astype(int) - np.asarray(one["rgb"]).astype(int))
            assert diff.max() <= 1
    assert len(traces) == 1
    # The mjx.ray reference over the same batch (batched data and model fields).
    dxs = jax.tree.map(lambda *a: jnp.stack(a), *[mjx.put_data(_MODEL, d) for d in datas[:2]])
    act = jnp.broadcast_to(jnp.asarray(ACTIVE), (2, _MODEL.ngeom))
    ref = jax.jit(lambda dx, p, s, a: render_ref_batch(mx, dx, p, cfg, geom_size=s, active=a))(
        dxs, jnp.asarray(poses[:2]), jnp.asarray(sizes[:2]), act)
    fast = fn(xpos[:2], xmat[:2], table.__class__(table.geom_type, jnp.asarray(sizes[:2]),
                                                  table.rgba, table.texture, table.active),
              jnp.asarray(poses[:2]))
    for k in range(2):
        ids = np.asarray(ref["geom_id"][k])
        off = ~_edges(ids)
        np.testing.assert_array_equal(np.asarray(fast["geom_id"][k])[off], ids[off])
        np.testing.assert_allclose(np.asarray(fast["depth"][k])[off],
                                   np.asarray(ref["depth"][k])[off], atol=1e-4)
    assert len(traces) == 1
