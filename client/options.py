"""Fields for configuration dataclasses that carry their own help text."""

from __future__ import annotations

import argparse
from dataclasses import MISSING, field, fields, is_dataclass
from types import UnionType
from typing import Any, Union, get_args, get_origin, get_type_hints


def option(help: str, default: Any) -> Any:
    """A dataclass field with a default and `metadata["help"]` (for --help and docs)."""
    return field(default=default, metadata={"help": help})


def required(help: str) -> Any:
    """A dataclass field without a default: a required flag on the command line."""
    return field(metadata={"help": help})


# ------------------------------------------------------------------ command lines from dataclasses


def _resolve(kind: Any) -> tuple[Any, bool]:
    """(the underlying type, whether None is allowed) for `X`, `X | None`, `Optional[X]`."""
    args = [a for a in get_args(kind) if a is not type(None)]
    if get_origin(kind) in (Union, UnionType) and len(args) == 1:
        return args[0], True
    return kind, False


def add_options(parser: argparse.ArgumentParser, cls: type, prefix: str = "", skip: tuple[str, ...] = ()) -> None:
    """One --flag per field of the config dataclass `cls` (nested dataclasses become --<name>-<field>).

    Help text comes from each field's `option(help, default)`; bools get --x / --no-x; tuples
    take that many values (or one or more for `tuple[T, ...]`); fields without a default are required.
    """
    hints = get_type_hints(cls)
    for f in fields(cls):
        if f.name in skip:
            continue
        name = prefix + f.name
        kind, optional = _resolve(hints[f.name])
        if is_dataclass(kind):
            group = parser.add_argument_group(f"{name.replace('_', ' ')} ({kind.__name__})")
            add_options(group, kind, prefix=f"{name}_")  # type: ignore[arg-type]
            continue
        flag = "--" + name.replace("_", "-")
        default = f.default if f.default is not MISSING else MISSING
        text = f.metadata.get("help", "")
        shown = default is not MISSING and default is not None and "default" not in text
        kwargs: dict[str, Any] = {"dest": name, "help": f"{text} (default: %(default)s)" if shown else text}
        if default is MISSING:
            kwargs["required"] = True
        else:
            kwargs["default"] = default
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif get_origin(kind) is tuple:
            items = get_args(kind)
            kwargs["type"] = items[0]
            kwargs["nargs"] = "+" if len(items) == 2 and items[1] is Ellipsis else len(items)
            kwargs["metavar"] = items[0].__name__.upper()
        else:
            kwargs["type"] = kind
            if optional:
                kwargs["metavar"] = kind.__name__.upper()
        parser.add_argument(flag, **kwargs)


def from_options(cls: type, args: argparse.Namespace, prefix: str = "", **given: Any) -> Any:
    """Build `cls` from the parsed flags `add_options` made; `given` fills skipped fields."""
    hints = get_type_hints(cls)
    values: dict[str, Any] = {}
    for f in fields(cls):
        if f.name in given:
            values[f.name] = given[f.name]
            continue
        name = prefix + f.name
        kind, _ = _resolve(hints[f.name])
        if is_dataclass(kind):
            values[f.name] = from_options(kind, args, prefix=f"{name}_")  # type: ignore[arg-type]
        elif hasattr(args, name):
            value = getattr(args, name)
            values[f.name] = tuple(value) if isinstance(value, list) else value
    return cls(**values)
