"""Errors the CLI turns into one-line messages: bad input exits 2, a part not yet built exits 1."""


class InputError(ValueError):
    """The user gave input we cannot use (bad file, bad flag value, empty region...). Exit code 2."""


class NotBuiltError(RuntimeError):
    """A command or backend whose implementation is not part of this build. Exit code 1."""
