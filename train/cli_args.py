"""Argument parsing shared by the training commands: one-sentence errors, exit code 2."""

from __future__ import annotations

import argparse


class UsageError(Exception):
    """A bad command-line value; the message is one sentence."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser that raises ``UsageError`` (one sentence) instead of exiting."""

    def error(self, message):
        head, sep, rest = message.partition(": ")
        if sep and head.startswith("argument ") and rest.startswith(head[len("argument "):]):
            message = rest  # "argument --pairs: --pairs must ..." -> "--pairs must ..."
        raise UsageError(message[0].upper() + message[1:].rstrip(".") + ".")


def int_at_least(name: str, low: int):
    """An argparse ``type`` accepting integers >= ``low``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{name} must be at least {low}, got {value}")
        return value

    return parse
