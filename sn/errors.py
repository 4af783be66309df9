"""The project's own user errors: each message names the file or config key and the fix, so
`python -m sn.run` prints the message alone (HYDRA_FULL_ERROR=1 shows the traceback too).
No imports: every layer may raise these."""


class UserError(Exception):
    """An error the user causes and can fix from the message."""


class ConfigError(UserError, ValueError):
    """A config value that cannot be used."""


class DivergedError(UserError, FloatingPointError):
    """Training whose loss or metric became non-finite: the message names the step and the fix."""
