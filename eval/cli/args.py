"""Argument parsing of every `cavr` command: one parser class, one-sentence errors.

`Parser.error` raises `UsageError` (one sentence naming the value and what is allowed); the
command's entry point prints it after its name (`cavr eval: --episodes must ...`) and exits
with code 2. The training commands (`train/`) use the same class."""

from __future__ import annotations

import argparse
import re

from envs.levels import LEVELS
from eval.errors import UsageError

__all__ = ["Parser", "UsageError", "agent_help", "positive_int", "int_at_least"]


class Parser(argparse.ArgumentParser):
    """argparse whose errors are one sentence (no usage dump), raised as `UsageError`."""

    def error(self, message):
        m = re.match(r"argument (\S+): (.*)", message)
        if m:  # our own type errors already name the flag
            flag = m.group(1).split("/")[0]
            message = m.group(2) if flag in m.group(2) else f"{flag}: {m.group(2)}"
        err = UsageError(f"{message[0].upper()}{message[1:].rstrip('.')}.")
        err.prog = self.prog  # the (sub)command whose arguments were wrong
        raise err


def int_at_least(name: str, low: int):
    """An argparse `type` accepting integers >= `low`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got '{text}'") from None
        if value < low:
            what = "a positive integer" if low == 1 else f"at least {low}"
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {value}")
        return value

    return parse


def agent_help(exclude: tuple[str, ...] = ()) -> str:
    """The `--agent` help: the agents of `cavr_jax.registry` (a table; no JAX import)."""
    from cavr_jax.registry import AGENTS

    names = [n for n in AGENTS if n not in exclude]
    return (f"one of {', '.join(names)} (default cavr): "
            + "; ".join(f"{n}, {AGENTS[n].summary}" for n in names))


def positive_int(name: str):
    """An argparse `type` accepting integers >= 1."""
    return int_at_least(name, 1)


def add_feasibility_args(p) -> None:
    """`cavr check-feasibility`'s options (also `python -m eval.jobs.feasibility_check`'s)."""
    p.add_argument("--dataset", default="roomr", help="roomr or mrmir (default roomr)")
    p.add_argument("--split", default="test", help="train, val or test (default test)")
    p.add_argument("--episodes", type=positive_int("--episodes"), default=None,
                   help="episodes to check (default: the whole split)")
    p.add_argument("--stride", type=positive_int("--stride"), default=1,
                   help="check rows 0, stride, 2 stride, ... (default 1)")
    p.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    p.add_argument("--data", default=None, help="read this dataset folder instead of generating")
    p.add_argument("--level", default="standard", choices=LEVELS,
                   help="generator level (default standard)")
    p.add_argument("--json", default=None, help="also write the record to this file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=positive_int("--workers"), default=1,
                   help="processes sharing the episodes (default 1)")
