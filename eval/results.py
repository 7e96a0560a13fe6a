"""The result schema: every key of an episode's result declared once.

`episodes.csv`'s columns, `metrics.json`'s summaries and the printed table are derived from
`KEYS`. A key the episode program must produce (`source="program"`) and does not is an
error (`episode_rows` raises), never a silent NaN.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cavr_jax.executor import FAIL_KEYS, FAIL_MEANING


@dataclasses.dataclass(frozen=True)
class ResultKey:
    """One per-episode result.

    Attributes:
      name: the column of episodes.csv and the key of the episode program's output.
      meaning: one line for a reader of the CSV.
      source: "dataset" (from the dataset's arrays) or "program" (the episode program).
      summary: where metrics.json summarises it: "unshuffle", "walkthrough", "match" (mean
        with a 95% interval under `summary/name`), or None (per-episode only).
      bounds: the metric's range, to clip its interval (None: unbounded).
      table: its place in the command's printed summary table (0: not printed).
    """

    name: str
    meaning: str
    source: str = "program"
    summary: str | None = None
    bounds: tuple[float | None, float | None] = (None, None)
    table: int = 0


KEYS: tuple[ResultKey, ...] = (
    ResultKey("episode_id", "episode id within the split", "dataset"),
    ResultKey("changes", "objects moved plus openables changed", "dataset"),
    ResultKey("area", "floor area of the room or apartment (m^2)", "dataset"),
    ResultKey("success", "RoomR Success: every object at its goal (end energy 0)",
              summary="unshuffle", bounds=(0.0, 1.0), table=1),
    ResultKey("fixed_strict", "RoomR Fixed Strict: fixed / initially misplaced, 0 if anything "
              "correct at the start ends misplaced", summary="unshuffle", bounds=(0.0, 1.0),
              table=2),
    ResultKey("misplaced", "RoomR Misplaced: end misplaced / initially misplaced",
              summary="unshuffle", bounds=(0.0, None), table=4),
    ResultKey("energy_remaining", "RoomR Energy Remaining: end energy / start energy",
              summary="unshuffle", bounds=(0.0, None), table=3),
    ResultKey("start_energy", "total energy of the shuffled room"),
    ResultKey("end_energy", "total energy at the end"),
    ResultKey("steps_walkthrough", "walkthrough actions taken", summary="walkthrough"),
    ResultKey("steps_unshuffle", "unshuffle (retrace) actions taken"),
    ResultKey("steps_rearrange", "rearrangement actions taken"),
    ResultKey("coverage", "fraction of the reachable floor seen in the walkthrough",
              summary="walkthrough", bounds=(0.0, 1.0)),
    ResultKey("objects_seen_close", "fraction of the objects seen from within epsilon_d",
              summary="walkthrough", bounds=(0.0, 1.0)),
    ResultKey("objects_seen", "fraction of the objects seen at all in the walkthrough"),
    ResultKey("entities_moved", "entities of the diff-cloud's moved part"),
    ResultKey("entities_protruding", "entities of the diff-cloud's protruding part"),
    ResultKey("entities_dropped", "clusters beyond the entity capacity"),
    ResultKey("matches", "matched (moved, protruding) pairs (oracle: true changes)",
              summary="match"),
    ResultKey("goals", "goals given to the executor (oracle: the true changes)"),
    ResultKey("picked", "successful pick-ups"),
    ResultKey("placed", "goals placed by a snap"),
    ResultKey("opened", "goals opened or closed"),
    ResultKey("released", "drops that emptied the hand without a snap"),
    *(ResultKey(f"fail_{name}", f"goals not done: {meaning}")
      for name, meaning in FAIL_MEANING.items()),
    ResultKey("aligned_frames", "unshuffle frames aligned with a walkthrough frame"),
    ResultKey("overflow_moved", "moved points lost to the diff-cloud's capacity"),
    ResultKey("overflow_protruding", "protruding points lost to the diff-cloud's capacity"),
)

BY_NAME = {k.name: k for k in KEYS}
COLUMNS = tuple(k.name for k in KEYS)
PROGRAM_KEYS = tuple(k.name for k in KEYS if k.source == "program")
# the RoomR metrics, in the printed table's order
TABLE_KEYS = tuple(k.name for k in sorted((k for k in KEYS if k.table), key=lambda k: k.table))


class MissingResultError(KeyError):
    """The episode program's output lacks a declared key."""


def check_output(out: dict) -> None:
    """Raises `MissingResultError` naming every declared program key missing from `out`."""
    missing = [k for k in PROGRAM_KEYS if k not in out]
    if missing:
        raise MissingResultError(f"the episode program's output lacks {', '.join(missing)}")


def episode_rows(arrays, rows, out) -> list[dict]:
    """Result rows of one batch: the dataset's columns plus the program's outputs."""
    check_output(out)
    res = []
    for j, e in enumerate(rows):
        r = {"episode_id": int(arrays["episode_id"][e]),
             "changes": int(arrays["moved"][e].sum() + arrays["open_changed"][e].sum()),
             "area": float(arrays["area"][arrays["scene_index"][e]])}
        for k in PROGRAM_KEYS:
            r[k] = float(out[k][..., j])
        res.append(r)
    return res


def mean_ci(x, lo=0.0, hi=None, z: float = 1.96, key: str = "ci95") -> dict:
    """Mean and a normal-approximation interval (95% at z = 1.96) under `key`, clipped to
    [lo, hi]. The values are clipped to [lo, hi] first: a float32 sum can put a bounded metric a
    rounding step outside its range (a coverage of 1.0000000060), and the interval must then
    still contain the mean."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    x = np.clip(x, -np.inf if lo is None else lo, np.inf if hi is None else hi)
    if len(x) == 0:
        return {"mean": None, key: None, "n": 0}
    half = z * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else 0.0
    a, b = x.mean() - half, x.mean() + half
    a = a if lo is None else max(a, lo)
    b = b if hi is None else min(b, hi)
    return {"mean": float(x.mean()), key: [float(a), float(b)], "n": int(len(x))}


def summarize(rows: list[dict]) -> dict:
    """metrics.json's summaries of a set of rows: `section/name` -> mean and 95% interval."""
    return {f"{k.summary}/{k.name}": mean_ci([r[k.name] for r in rows], *k.bounds)
            for k in KEYS if k.summary is not None}


def execution_table(rows: list[dict]) -> dict:
    """metrics.json's `execution/...`: the executor's goals summed over the episodes, how many
    were done (placed by a snap, opened) and the rest by cause, with fractions of the goals."""
    total = {k: int(sum(r[k] for r in rows)) for k in ("goals", "picked", "placed", "opened",
                                                       "released") + FAIL_KEYS}
    goals = max(total["goals"], 1)
    out = {f"execution/{k}": v for k, v in total.items()}
    out["execution/done_frac"] = (total["placed"] + total["opened"]) / goals
    for k in FAIL_KEYS:
        out[f"execution/{k}_frac"] = total[k] / goals
    return out


def print_execution(metrics: dict) -> None:
    """The failure table: the executor's goals not done, by cause."""
    g = metrics["execution/goals"]
    print(f"  executor: {g} goals, {metrics['execution/placed']} placed by a snap, "
          f"{metrics['execution/opened']} opened/closed ({metrics['execution/done_frac']:.3f})")
    for k in FAIL_KEYS:
        if metrics[f"execution/{k}"]:
            print(f"    {k[5:]:12s} {metrics[f'execution/{k}']:6d}  "
                  f"{metrics[f'execution/{k}_frac']:.3f}  {FAIL_MEANING[k[5:]]}")


def print_table(title: str, metrics: dict) -> None:
    print(title)
    for name in TABLE_KEYS:
        m = metrics[f"{BY_NAME[name].summary}/{name}"]
        ci = "" if m["ci95"] is None else f"  [{m['ci95'][0]:.3f}, {m['ci95'][1]:.3f}]"
        mean = float("nan") if m["mean"] is None else m["mean"]
        print(f"  {name:18s} {mean:.3f}{ci}")
