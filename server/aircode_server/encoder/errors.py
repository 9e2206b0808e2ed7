"""Errors raised by the encoder package (kept here so every module can raise them without import cycles)."""


class WeightsError(RuntimeError):
    """A weights file is missing, unreadable, corrupt or made for another configuration."""
