"""Checked reads of decoded msgpack fields, and how a peer's value is named in an error message.

Error messages go back to whoever sent the value, so they describe it in protocol terms (its
msgpack type, a number, a short printable string) and never embed a Python repr, which could
be long, could carry control characters and says nothing to a client in another language.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack

MAX_ID_LENGTH = 128
MAX_IMAGE_SIDE = 8192
_SHOWN_CHARS = 40


class FieldError(ValueError):
    """A field is missing or invalid; the message names the field and what it must be."""


def describe(value: Any) -> str:
    """A short protocol-level description of a decoded msgpack value, safe to send back."""
    if value is None:
        return "nil"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return f"the integer {value}" if abs(value) < 10**15 else "a very large integer"
    if isinstance(value, float):
        return f"the float {value:.6g}"
    if isinstance(value, str):
        shown = "".join(c if c.isprintable() and c.isascii() else "?" for c in value[:_SHOWN_CHARS])
        more = "..." if len(value) > _SHOWN_CHARS else ""
        return f'the string "{shown}{more}"'
    if isinstance(value, bytes | bytearray | memoryview):
        return f"binary data ({len(value)} bytes)"
    if isinstance(value, msgpack.ExtType):  # a namedtuple: not an array
        return f"a msgpack extension value (type {value.code})"
    if isinstance(value, list | tuple):
        return f"an array of {len(value)}"
    if isinstance(value, dict):
        return f"a map of {len(value)} {'entry' if len(value) == 1 else 'entries'}"
    return "a value of an unsupported msgpack type"


def is_int(value: Any) -> bool:
    """A msgpack integer: not a bool, not a float that happens to be whole."""
    return type(value) is int


def short_str(value: Any) -> str | None:
    """An id as a peer gave it, where one may be missing: None unless short and printable."""
    return value if isinstance(value, str) and len(value) <= MAX_ID_LENGTH and value.isprintable() else None


def require_str(message: dict[str, Any], key: str, limit: int = MAX_ID_LENGTH) -> str:
    """An id field: 1..limit printable characters. Ids go into log lines: a newline or a terminal
    escape in one would let a peer write lines of its own into the server's log."""
    value = message.get(key)
    if not isinstance(value, str) or not value or len(value) > limit or not value.isprintable():
        raise FieldError(
            f"{key} must be a non-empty string of at most {limit} printable characters (no control "
            f"characters), got {describe(value)}"
        )
    return value


def finite_number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise FieldError(f"{name} must be a finite number, got {describe(value)}")
    return float(value)


def optional_finite(message: dict[str, Any], key: str) -> float | None:
    value = message.get(key)
    return None if value is None else finite_number(value, key)
