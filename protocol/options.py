"""Fields for configuration dataclasses that carry their own help text."""

from __future__ import annotations

from dataclasses import field
from typing import Any


def option(help: str, default: Any) -> Any:
    """A dataclass field with a default and `metadata["help"]` (for --help and docs)."""
    return field(default=default, metadata={"help": help})
