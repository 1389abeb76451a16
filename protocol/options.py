"""Fields for configuration dataclasses that carry their own help text (and their command-line flag).

A config dataclass declares each option once: name, type, default and help. `arguments.py`
turns those fields into argparse flags and the parsed flags back into the dataclass, so the
command lines cannot drift from the defaults.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import MISSING, dataclass, field
from typing import Any


@dataclass(frozen=True)
class OneOf:
    """Marks fields of which at most one may be given on the command line (at least one if required)."""

    name: str
    required: bool = False


def option(
    help: str,
    default: Any = MISSING,
    *,
    flag: str | None = None,
    metavar: str | None = None,
    choices: Sequence[Any] | None = None,
    repeatable: bool = False,
    env: str | None = None,
    off: str | None = None,
    shortcuts: dict[str, tuple[Any, str]] | None = None,
    one_of: OneOf | None = None,
    group: str | None = None,
    cli: bool = True,
) -> Any:
    """A dataclass field with `metadata["help"]` (for --help and docs); no default means required.

    The keywords only shape the generated command line: `flag` replaces `--field-name`;
    `repeatable` makes a tuple field a repeated flag (`--x a --x b`) instead of one flag with
    several values; `env` names an environment variable that supplies the default at start;
    `off` is the help of the `--no-x` flag of a bool that defaults to True, or of an optional field
    with a default (which sets it to None);
    `shortcuts` adds flags that set one value (`{"legacy-ranges": ("legacy-2024", "help")}`);
    `one_of` puts the flag in a mutually exclusive group; `group` names its --help section;
    `cli=False` keeps the field off the command line.
    """
    metadata = {
        "help": help,
        "flag": flag,
        "metavar": metavar,
        "choices": tuple(choices) if choices is not None else None,
        "repeatable": repeatable,
        "env": env,
        "off": off,
        "shortcuts": dict(shortcuts or {}),
        "one_of": one_of,
        "group": group,
        "cli": cli,
    }
    return field(default=default, metadata=metadata)


def section(help: str, factory: Callable[[], Any], *, group: str | None = None, cli: bool = True) -> Any:
    """A nested config dataclass field: its own fields become flags, in `group` unless they name one."""
    return field(default_factory=factory, metadata={"help": help, "group": group, "cli": cli})
