"""Exceptions. The CLI turns any :class:`DiffcapError` into one line and exit code 2."""


class DiffcapError(Exception):
    """Base class for errors a user can act on (bad input, missing files, bad config)."""


class InputError(DiffcapError):
    """An input file or value is missing, corrupt or inconsistent. The message names it."""


class ConfigError(DiffcapError):
    """A configuration (TOML preset or override) is invalid. The message names the key."""


class EnvironmentProblem(DiffcapError):
    """The machine lacks something diffcap needs (e.g. libLLVM >= 16). The message says the fix."""
