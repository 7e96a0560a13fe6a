"""The episode program's settings from plain values: presets, `--set` parsing, parameters,
the encoder checkpoint. The jobs (`eval.jobs`) and the benches build their episode
configuration here; nothing here reads an argparse Namespace."""

from __future__ import annotations

import dataclasses
import importlib
import math
import os

import jax.numpy as jnp

from eval import episode as EP
from eval.errors import UsageError

# Stage lengths and frame size per (family, preset); `--set` overrides any of them.
PRESETS = {
    ("roomr", "quick"): {"resolution": 24, "walk_steps": 80, "unshuffle_steps": 80,
                         "rearrange_steps": 150, "diff_capacity": 1024, "settle_steps": 60},
    ("roomr", "full"): {},
    ("mrmir", "quick"): {"resolution": 24, "walk_steps": 150, "unshuffle_steps": 150,
                         "rearrange_steps": 250, "diff_capacity": 2048, "settle_steps": 60},
    ("mrmir", "full"): {"walk_steps": 800, "unshuffle_steps": 800, "rearrange_steps": 600,
                        "diff_capacity": 4096},
    # RoomR's 224x224 frames and budgets; the agent keeps every 4th walkthrough pixel (56x56
    # frames: 6.6 MB a room instead of 106 MB), the diff-cloud sized for them
    ("roomr", "paper"): {"resolution": 224, "frame_stride": 4, "diff_capacity": 4096},
    ("mrmir", "paper"): {"resolution": 224, "frame_stride": 4, "walk_steps": 800,
                         "unshuffle_steps": 800, "rearrange_steps": 600, "diff_capacity": 4096},
}


# Allowed ranges of the traced parameters: (low, high, low inclusive).
PARAM_RANGES = {"epsilon_d": (0.0, None, False), "change_threshold": (0.0, None, True),
                "dbscan_eps": (0.0, None, False), "dbscan_min_samples": (1, None, True),
                "min_weight": (None, None, True), "label_noise": (0.0, 1.0, True),
                "match_weights": (0, len(EP.MATCH_MODES) - 1, True),
                # sensor noise (`envs.sensors`); a move must land nearer its cell than the next
                "depth_noise": (0.0, None, True), "depth_dropout": (0.0, 1.0, True),
                "rgb_noise": (0.0, 1.0, True), "exposure_change": (0.0, 2.0, True),
                "pose_drift": (0.0, 0.1, True), "heading_drift": (0.0, 10.0, True),
                "move_noise": (0.0, 0.1, True)}


def parse_param_value(key: str, text: str, flag: str = "--set"):
    """One traced parameter's value from text (match_weights also takes a mode name)."""
    text = text.strip()
    if key == "match_weights" and text in EP.MATCH_MODES:
        return EP.MATCH_MODES.index(text)
    kind = int if key in EP.INT_PARAMS else float
    try:
        v = kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        if key == "match_weights":
            what = f"one of {', '.join(EP.MATCH_MODES)} (or 0-{len(EP.MATCH_MODES) - 1})"
        raise UsageError(f"{flag} {key} needs {what}, got '{text}'.") from None
    lo, hi, inclusive = PARAM_RANGES[key]
    if (lo is not None and (v < lo or (v == lo and not inclusive))) or \
            (hi is not None and v > hi) or (kind is float and not math.isfinite(v)):
        rng = f"{'>=' if inclusive else '>'} {lo}" if hi is None else f"between {lo} and {hi}"
        raise UsageError(f"{flag} {key} must be {rng}, got {text}.")
    return v


NOT_SETTABLE = ("agent", "family", "level", "render_capacity")  # flags, or derived from the dataset


def parse_sets(items) -> tuple[dict, dict]:
    """--set key=value pairs -> (traced params, static config overrides)."""
    params, static = {}, {}
    fields = {f.name: f for f in dataclasses.fields(EP.EpisodeConfig)}
    for item in items or []:
        if "=" not in item:
            raise UsageError(f"--set expects key=value, got '{item}'.")
        key, value = item.split("=", 1)
        if key in EP.PARAM_NAMES:
            params[key] = parse_param_value(key, value)
        elif key in fields and key not in NOT_SETTABLE:
            kind = type(getattr(EP.EpisodeConfig(), key))
            try:
                static[key] = (value.lower() in ("1", "true", "yes")) if kind is bool else \
                    kind(value)
            except ValueError:
                raise UsageError(f"--set {key} needs a {kind.__name__}, got '{value}'.") from None
            if kind is int and static[key] <= 0:
                raise UsageError(f"--set {key} must be a positive integer, got {value}.")
        else:
            known = ", ".join(list(EP.PARAM_NAMES) + [k for k in fields
                                                      if k not in NOT_SETTABLE])
            raise UsageError(f"Unknown parameter '{key}'; known: {known}.")
    return params, static


def make_params(values: dict) -> EP.Params:
    p = EP.default_params()._asdict()
    for k, v in values.items():
        p[k] = jnp.asarray(v, jnp.asarray(p[k]).dtype)
    return EP.Params(**p)


def load_encoder_params(path):
    from cavr_jax import encoder_io

    default = os.path.join(os.path.dirname(encoder_io.__file__), "checkpoints", "default")
    path = path or default
    if not os.path.exists(path) and path == default:
        return None, None  # no shipped checkpoint in this checkout: random-free visual-only
    cfg, params = encoder_io.load_encoder(path)
    return cfg, params


def shipped_checkpoint(name: str) -> str:
    """The folder of a checkpoint shipped in the package (`cavr_jax/checkpoints/<name>`)."""
    from cavr_jax import encoder_io

    return os.path.join(os.path.dirname(encoder_io.__file__), "checkpoints", name)


def load_models(cfg: EP.EpisodeConfig, encoder=None, visual_encoder=None, semantic_model=None):
    """The learned parts `cfg`'s agent needs (`cavr_jax.agent.Models`) and the geometric
    encoder's config: each from its path, or the shipped checkpoint where the path is None.
    A missing shipped geometric encoder leaves the agent visual-only; a missing learned part
    the setting asks for, or a bad checkpoint, is a UsageError naming the path.

    Returns `(encoder config or None, Models)`."""
    from cavr_jax.agent import Models

    needs = cfg.needs()
    enc_cfg, geometric = load_encoder_params(encoder) if "encoder" in needs else (None, None)
    learned = {}
    for need, flag, path, module, load, error in (
            ("visual", "--visual-encoder", visual_encoder, "cavr_jax.visual_encoder",
             "load_visual_encoder", "VisualEncoderCheckpointError"),
            ("semantic", "--semantic-model", semantic_model, "cavr_jax.semantic",
             "load_semantic_model", "SemanticCheckpointError")):
        if need not in needs:
            continue
        mod = importlib.import_module(module)
        try:
            learned[need] = getattr(mod, load)(path or shipped_checkpoint(need))
        except getattr(mod, error) as err:
            raise UsageError(f"{flag}: {err}") from None
    visual, semantic = learned.get("visual"), learned.get("semantic")
    return enc_cfg, Models(geometric, visual, semantic)


def default_render_kernel() -> str:
    """The frame kernel a run gets unless `--set render_kernel=...` says otherwise: the
    whole-frame Pallas kernel on a GPU (2x the scan's frames/s on an H100, docs/PERFORMANCE.md),
    the scan elsewhere (the Pallas kernels only run interpreted on a CPU)."""
    import jax

    return "pallas-shade" if jax.default_backend() == "gpu" else "scan"


def episode_config(agent: str, dataset: str, preset: str, static_over: dict,
                   level: str = "standard") -> EP.EpisodeConfig:
    static = dict(PRESETS[(dataset, preset)], **static_over)
    static.setdefault("render_kernel", default_render_kernel())
    cfg = EP.EpisodeConfig(agent=agent, family=dataset, level=level)
    try:
        return dataclasses.replace(cfg, **static)
    except (TypeError, ValueError) as err:
        raise UsageError(f"Bad episode setting: {err}.") from None


def check_agent(agent: str) -> None:
    if agent not in EP.AGENTS:
        raise UsageError(f"Unknown agent '{agent}'; known: {', '.join(EP.AGENTS)}.")


def needs_encoder(agent: str) -> bool:
    return "encoder" in EP.AGENT_REGISTRY[agent].needs
