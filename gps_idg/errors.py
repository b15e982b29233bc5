"""The one error of an invalid setting, shared by every layer (no imports of gps_idg).

`ConfigError(field, problem)` names what is wrong (a dotted config field, a command-line option,
a file) and says what is wrong with it, on one line: `gps.kl_step: must be > 0, got -1.0`.
Config dataclasses raise it from `__post_init__` through `require`; the loader
(`gps_idg.config`) prefixes the field with its section's path, and `python -m gps_idg.run`
prints it as `error: <field>: <problem>` with exit code 2. The maths modules import it from
here, so they stay free of the loader (`gps_idg.config` re-exports both names).
"""

from __future__ import annotations

__all__ = ["ConfigError", "require", "check", "one_line", "describe_error"]


def one_line(text: object) -> str:
    """`text` as one line: its lines joined by spaces, surrounding blanks dropped."""
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


def describe_error(err: BaseException, limit: int | None = None) -> str:
    """An exception as one line, `Type: message` (cut to `limit` characters, ending in "...")."""
    text = one_line(f"{type(err).__name__}: {err}")
    return text if limit is None or len(text) <= limit else text[: limit - 3] + "..."


class ConfigError(ValueError):
    """An invalid setting: `field` names it (dotted path, option or file), `problem` says what
    is wrong. Its message is one line, `field: problem`."""

    def __init__(self, field: str, problem: str):
        self.field = one_line(field)
        self.problem = one_line(problem)
        super().__init__(f"{self.field}: {self.problem}")

    def prefixed(self, prefix: str) -> "ConfigError":
        """The same error with `prefix.` before its field (the section it was found in)."""
        return ConfigError(f"{prefix}.{self.field}" if prefix else self.field, self.problem)

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.field, self.problem))


def require(condition: bool, field: str, problem: str) -> None:
    """Raise `ConfigError(field, problem)` unless `condition` holds."""
    if not condition:
        raise ConfigError(field, problem)


check = require
"""Another name of `require`."""
