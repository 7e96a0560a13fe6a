"""User-facing errors of the `cavr` commands."""


class UsageError(ValueError):
    """A bad argument; the message is one sentence naming the value and what is allowed."""
