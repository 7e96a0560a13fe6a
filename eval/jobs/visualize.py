"""`cavr visualize`: figures and a video of one episode (like Fig. 5 of the CAVR paper).

Runs the episode program with per-step records (`eval.episode.record_program`) on one dataset
row, the same episode (same PRNG key) as in `cavr eval`, and writes into `--out`:
`walkthrough_map.png` (the agent's observation distance map growing along its trajectory),
`diff_cloud.png` (the diff-cloud's moved and protruding points growing during the unshuffle
retrace), `matched_goals.png` (true changes, entities, executor goals, final positions),
`episode.gif` (agent view beside a top-down view, one frame per step; not with --no-video),
`metrics.json` and `config.json`. Every file is written to a temporary name, then renamed.
"""

from __future__ import annotations

import dataclasses
import io
import os
import time

import numpy as np

from eval.errors import UsageError
from eval.jobs.files import write_bytes_atomic, write_json_atomic

CELL = 0.05  # observation map cell (metres)
LATTICE = 0.25  # reachable lattice spacing (metres); cell i is at x = 0.25 i
MOVED_C, PROT_C = "tab:blue", "tab:orange"
VIEW = 192  # pixels per panel of the video
MAX_FRAMES = 400


# ---------------------------------------------------------------- pure helpers (tested)

def added_at(counts, capacity: int) -> np.ndarray:
    """Step at which each diff-cloud slot was filled: slots fill in order, so slot i was added
    at the first step whose recorded count exceeds i; `len(counts)` for a slot never filled."""
    return np.searchsorted(np.asarray(counts), np.arange(capacity), side="right")


def moments(steps: np.ndarray, fractions) -> list[int]:
    """The entries of `steps` (active step indices) at the given fractions of the way."""
    if len(steps) == 0:
        return [0 for _ in fractions]
    return [int(steps[int(round(f * (len(steps) - 1)))]) for f in fractions]


def room_bounds(rects, reachable, margin: float = 0.4) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) around the rooms (NaN rows unused) or, failing that, the reachable
    lattice cells."""
    r = np.asarray(rects, float)
    r = r[np.isfinite(r).all(axis=1)]
    if len(r):
        x0, y0, x1, y1 = r[:, 0].min(), r[:, 1].min(), r[:, 2].max(), r[:, 3].max()
    else:
        ij = np.argwhere(np.asarray(reachable)) * LATTICE
        ij = ij if len(ij) else np.zeros((1, 2))
        x0, y0 = ij.min(0)
        x1, y1 = ij.max(0)
    return x0 - margin, y0 - margin, x1 + margin, y1 + margin


def frame_indices(n: int, max_frames: int = MAX_FRAMES) -> np.ndarray:
    """Every k-th of `n` frames, k the smallest step that keeps at most `max_frames`."""
    return np.arange(0, n, max(1, -(-n // max_frames)))


# ---------------------------------------------------------------- figures (matplotlib)

def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save_fig(fig, path: str) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _pyplot().close(fig)
    write_bytes_atomic(path, buf.getvalue())


def _room(ax, truth, bounds, reachable=False):
    from matplotlib.patches import Rectangle

    if reachable:
        from matplotlib.colors import ListedColormap
        reach = np.ma.masked_where(~truth["reachable"].T, truth["reachable"].T)
        n = truth["reachable"].shape
        ax.imshow(reach, origin="lower", cmap=ListedColormap(["#dff0d8"]), interpolation="none",
                  extent=[-LATTICE / 2, LATTICE * (n[0] - 0.5), -LATTICE / 2,
                          LATTICE * (n[1] - 0.5)])
    for x0, y0, x1, y1 in truth["room_rects"]:
        if np.isfinite([x0, y0, x1, y1]).all():
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="k", lw=1.2))
    ax.set_xlim(bounds[0], bounds[2])
    ax.set_ylim(bounds[1], bounds[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")


def walkthrough_figure(trace, bounds, path: str) -> None:
    plt = _pyplot()
    w = trace["walk"]
    active = np.nonzero(~w["done"])[0]
    ts = moments(active, (0.25, 0.5, 0.75, 1.0))
    od = w["observation_distance"]
    n = od.shape[1:]
    ext = [-0.275, -0.275 + CELL * n[0], -0.275, -0.275 + CELL * n[1]]
    fin = od[ts[-1]]
    vmax = float(min(np.nanmax(np.where(np.isfinite(fin), fin, np.nan), initial=1.0), 6.0))
    fig, axes = plt.subplots(1, len(ts), figsize=(4 * len(ts), 4.2), constrained_layout=True)
    for ax, t in zip(axes, ts):
        d = np.ma.masked_invalid(np.where(np.isfinite(od[t]), od[t], np.nan)).T
        im = ax.imshow(d, origin="lower", extent=ext, cmap="viridis", vmin=0, vmax=vmax,
                       interpolation="none")
        obst = np.ma.masked_where(~w["obstacle"][t].T, np.ones_like(d, float))
        ax.imshow(obst, origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=1.6,
                  interpolation="none")
        _room(ax, trace["truth"], bounds)
        xy = w["pose"][: t + 1, :2][~w["done"][: t + 1]]
        ax.plot(xy[:, 0], xy[:, 1], "-", c="w", lw=1.8)
        ax.plot(xy[:, 0], xy[:, 1], "-", c="crimson", lw=0.9)
        ax.plot(xy[-1:, 0], xy[-1:, 1], "o", c="crimson", ms=5)
        ax.set_title(f"walkthrough step {t}")
    axes[0].set_ylabel("y (m)")
    fig.colorbar(im, ax=list(axes), shrink=0.8, label="observation distance (m)")
    fig.suptitle("Observation distance map (grey: obstacles, red: trajectory)")
    _save_fig(fig, path)


def diff_cloud_figure(trace, bounds, path: str) -> None:
    plt = _pyplot()
    u, c = trace["unshuffle"], trace["cloud"]
    active = np.nonzero(~u["done"])[0]
    ts = moments(active, (1 / 3, 2 / 3, 1.0))
    at_m = added_at(u["moved_count"], len(c["moved_valid"]))
    at_p = added_at(u["protruding_count"], len(c["protruding_valid"]))
    fig, axes = plt.subplots(1, len(ts) + 1, figsize=(4 * len(ts) + 4.5, 4.2),
                             constrained_layout=True)
    for ax, t in zip(axes, ts):
        _room(ax, trace["truth"], bounds)
        m = c["moved_valid"] & (at_m <= t)
        p = c["protruding_valid"] & (at_p <= t)
        ax.scatter(*c["moved_xyz"][m, :2].T, s=6, c=MOVED_C, label=f"moved ({m.sum()})")
        ax.scatter(*c["protruding_xyz"][p, :2].T, s=6, c=PROT_C, label=f"protruding ({p.sum()})")
        ax.set_title(f"unshuffle step {t}")
        ax.legend(loc="upper right", fontsize=7, markerscale=3)
    axes[0].set_ylabel("y (m)")
    ax = axes[-1]
    steps = np.arange(len(u["moved_count"]))
    ax.plot(steps, u["moved_count"], c=MOVED_C, label="moved (walkthrough points)")
    ax.plot(steps, u["protruding_count"], c=PROT_C, label="protruding (unshuffle points)")
    for t in ts:
        ax.axvline(t, c="0.7", lw=0.8, ls="--")
    ax.set_xlabel("unshuffle step")
    ax.set_ylabel("points in the diff-cloud")
    ax.legend(fontsize=7)
    ax.set_box_aspect(1)
    fig.suptitle("Diff-cloud growing during the unshuffle retrace")
    _save_fig(fig, path)


def goals_figure(trace, bounds, path: str) -> None:
    from matplotlib.lines import Line2D

    plt = _pyplot()
    tr, en, g = trace["truth"], trace["entities"], trace["goals"]
    fig, ax = plt.subplots(figsize=(7.5, 7))
    _room(ax, tr, bounds, reachable=True)
    ok = tr["obj_valid"]
    s, gc, f = tr["start_centre"][ok], tr["goal_centre"][ok], tr["final_centre"][ok]
    for a, b in zip(s, gc):
        if np.linalg.norm(a[:2] - b[:2]) > 1e-2:
            ax.annotate("", xy=b[:2], xytext=a[:2],
                        arrowprops=dict(arrowstyle="->", color="tab:green", lw=1.2))
    for a, b in zip(g["pick"][g["valid"]], g["place"][g["valid"]]):
        ax.annotate("", xy=b[:2], xytext=a[:2],
                    arrowprops=dict(arrowstyle="-|>", color="tab:purple", lw=1.8, ls="--"))
    ax.scatter(*s[:, :2].T, marker="s", s=30, facecolor="none", ec="tab:red")
    ax.scatter(*gc[:, :2].T, marker="o", s=30, facecolor="none", ec="tab:green")
    ax.scatter(*f[:, :2].T, marker="x", s=28, c="k")
    mc = en["moved_centroid"][en["moved_valid"]]
    pc = en["protruding_centroid"][en["protruding_valid"]]
    ax.scatter(*mc[:, :2].T, marker="^", s=60, c=MOVED_C, ec="k", lw=0.5)
    ax.scatter(*pc[:, :2].T, marker="v", s=60, c=PROT_C, ec="k", lw=0.5)
    ax.set_ylabel("y (m)")
    handles = [
        Line2D([], [], ls="none", marker="s", mfc="none", mec="tab:red", label="start (true)"),
        Line2D([], [], ls="none", marker="o", mfc="none", mec="tab:green", label="goal (true)"),
        Line2D([], [], c="tab:green", label="true change start -> goal"),
        Line2D([], [], ls="none", marker="^", c=MOVED_C, label=f"moved entities ({len(mc)})"),
        Line2D([], [], ls="none", marker="v", c=PROT_C,
               label=f"protruding entities ({len(pc)})"),
        Line2D([], [], c="tab:purple", ls="--",
               label=f"executor goal pick -> place ({int(g['valid'].sum())})"),
        Line2D([], [], ls="none", marker="x", c="k", label="final position"),
        Line2D([], [], ls="none", marker="s", c="#dff0d8", label="reachable lattice")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8)
    ax.set_title("True changes, entities and executor goals")
    _save_fig(fig, path)


# ---------------------------------------------------------------- video (PIL)

def _video_frames(trace):
    """(stage, rgb, pose, goal index or -1) for every step where the env is not done."""
    out = []
    for stage, key in (("walkthrough", "walk"), ("unshuffle", "unshuffle"),
                       ("rearrange", "rearrange")):
        r = trace[key]
        for t in np.nonzero(~r["done"])[0]:
            goal = int(r["goal"][t]) if "goal" in r else -1
            out.append((f"{stage} step {t}", r["rgb"][t], r["pose"][t], goal))
    return [out[i] for i in frame_indices(len(out))]


def episode_gif(trace, bounds, path: str) -> int:
    from PIL import Image, ImageDraw, ImageFont

    x0, y0, x1, y1 = bounds
    scale = VIEW / max(x1 - x0, y1 - y0)
    ox, oy = (VIEW - (x1 - x0) * scale) / 2, (VIEW - (y1 - y0) * scale) / 2

    def px(x, y):
        return ox + (x - x0) * scale, VIEW - oy - (y - y0) * scale

    base = Image.new("RGB", (VIEW, VIEW), "white")
    d = ImageDraw.Draw(base)
    tr, g = trace["truth"], trace["goals"]
    for i, j in np.argwhere(tr["reachable"]):
        cx, cy = px(i * LATTICE, j * LATTICE)
        d.rectangle([cx - 1, cy - 1, cx + 1, cy + 1], fill=(200, 225, 200))
    for r in tr["room_rects"]:
        if np.isfinite(r).all():
            (a, b), (c, e) = px(r[0], r[3]), px(r[2], r[1])
            d.rectangle([a, b, c, e], outline=(0, 0, 0), width=2)
    for c in tr["goal_centre"][tr["obj_valid"]]:
        cx, cy = px(c[0], c[1])
        d.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], outline=(0, 150, 0), width=2)
    font = ImageFont.load_default()
    frames = []
    for title, rgb, pose, goal in _video_frames(trace):
        top = base.copy()
        dd = ImageDraw.Draw(top)
        if 0 <= goal < len(g["valid"]) and g["valid"][goal]:
            (a, b), (c, e) = px(*g["pick"][goal][:2]), px(*g["place"][goal][:2])
            dd.line([a, b, c, e], fill=(140, 60, 180), width=2)
        cx, cy = px(pose[0], pose[1])
        rad = 0.2 * scale
        dd.ellipse([cx - rad, cy - rad, cx + rad, cy + rad], fill=(220, 30, 60))
        dd.line([cx, cy, cx + 2.2 * rad * np.cos(pose[3]), cy - 2.2 * rad * np.sin(pose[3])],
                fill=(0, 0, 0), width=2)
        frame = Image.new("RGB", (2 * VIEW, VIEW + 18), "white")
        view = Image.fromarray(np.asarray(rgb, np.uint8)).resize((VIEW, VIEW), Image.NEAREST)
        frame.paste(view, (0, 18))
        frame.paste(top, (VIEW, 18))
        ImageDraw.Draw(frame).text((4, 3), title, fill=(0, 0, 0), font=font)
        frames.append(frame)
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=80,
                   loop=0)
    write_bytes_atomic(path, buf.getvalue())
    return len(frames)


# ---------------------------------------------------------------- the command

def _load_task(args):
    """(task, key) of the dataset row with episode_id `args.episode`."""
    import jax

    from envs import env as E
    from eval.jobs.datasets import get_dataset
    from eval.jobs.runner import episode_keys

    k = args.episode
    arrays, manifest = get_dataset(args.dataset, args.split, None if args.data else k + 1,
                                   args.seed, args.data, args.level)
    if manifest["family"] != args.dataset:
        raise UsageError(f"--data '{args.data}' holds a {manifest['family']} dataset, not "
                         f"{args.dataset}.")
    rows = np.nonzero(np.asarray(arrays["episode_id"]) == k)[0]
    if len(rows) == 0:
        raise UsageError(f"--episode {k} is not in '{args.data}' (episode ids "
                         f"{int(arrays['episode_id'].min())}..{int(arrays['episode_id'].max())}).")
    task = jax.tree.map(lambda x: x[0], E.tasks_from_dataset(arrays, [int(rows[0])]))
    return task, episode_keys(args.seed, [k])[0]


def run(args) -> int:
    from eval import episode as EP
    from eval import config as C
    from eval.jobs.datasets import check_writable

    shown = tuple(a for a in EP.AGENTS if a != "null")  # the null agent makes no figures
    if args.agent not in shown:
        raise UsageError(f"Unknown agent '{args.agent}' for figures; known: {', '.join(shown)}.")
    from envs.dataset import check_request

    total = check_request(args.dataset, args.split, None)  # unknown dataset or split
    if args.data is None and not 0 <= args.episode < total:
        raise UsageError(f"--episode must be between 0 and {total - 1} for "
                         f"{args.dataset}/{args.split}, got {args.episode}.")
    params_over, static_over = C.parse_sets(args.set)
    cfg = C.episode_config(args.agent, args.dataset, args.preset, static_over, args.level)
    check_writable(args.out)
    print(f"visualize: {args.agent} agent, {args.dataset}/{args.split} episode {args.episode}",
          flush=True)
    task, key = _load_task(args)
    _, models = C.load_models(cfg, args.encoder, args.visual_encoder, args.semantic_model)
    if models.geometric is None:
        cfg = dataclasses.replace(cfg, use_encoder=False)
    import jax

    print("visualize: compiling and running the recorded episode program (about a minute "
          "on a CPU) ...", flush=True)
    t0 = time.perf_counter()
    out, trace = EP.record_program(cfg)(C.make_params(params_over), task, models, key)
    out, trace = jax.device_get(jax.block_until_ready((out, trace)))
    trace = jax.tree.map(np.asarray, trace)
    print(f"visualize: episode ran in {time.perf_counter() - t0:.1f} s (success "
          f"{float(out['success']):.0f}, {int(out['matches'])} matches); drawing ...",
          flush=True)
    metrics = {k: float(v) for k, v in out.items()}
    config = {"command": "visualize", "dataset": args.dataset, "split": args.split,
              "episode": args.episode, "seed": args.seed, "agent": args.agent,
              "preset": args.preset, "data": args.data, "encoder": args.encoder,
              "params": params_over, "episode_config": dataclasses.asdict(cfg)}
    bounds = room_bounds(trace["truth"]["room_rects"], trace["truth"]["reachable"])
    files = ["walkthrough_map.png", "diff_cloud.png", "matched_goals.png"]
    walkthrough_figure(trace, bounds, os.path.join(args.out, files[0]))
    diff_cloud_figure(trace, bounds, os.path.join(args.out, files[1]))
    goals_figure(trace, bounds, os.path.join(args.out, files[2]))
    if not args.no_video:
        n = episode_gif(trace, bounds, os.path.join(args.out, "episode.gif"))
        files.append(f"episode.gif ({n} frames)")
    write_json_atomic(os.path.join(args.out, "metrics.json"), metrics)
    write_json_atomic(os.path.join(args.out, "config.json"), config)
    print(f"visualize: wrote {', '.join(files + ['metrics.json', 'config.json'])} -> "
          f"{args.out}")
    return 0
