"""Saying what is wrong with a file that does not load as a checkpoint.

torch's own messages describe its loader, not the file, and for several cases advise
`weights_only=False`, which would let the file run code: we never pass that advice on. The
file's first bytes tell a truncated copy from a text file, a web page, a Git LFS pointer or a
NumPy array; what a loaded file holds tells a training checkpoint from a bare state_dict.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

ZIP_MAGIC = b"PK\x03\x04"  # torch.save's format since 1.6
_PICKLED_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")
_STATE_DICT_KEYS = ("state_dict", "model", "policy", "model_state_dict", "ema")


def describe_unreadable(path: Path, error: BaseException) -> str:
    """Why `path` did not load with torch.load(weights_only=True), as one sentence with what to do."""
    size = path.stat().st_size
    try:
        with open(path, "rb") as file:  # the head only: a damaged checkpoint may be gigabytes
            head = file.read(512)
    except OSError as exc:  # unreadable (permissions, a folder): that is the answer then
        return f"{path} cannot be read ({exc.strerror or exc}): check its permissions"
    pickled = _PICKLED_GLOBAL.search(str(error))
    # torch writes a zip or a binary pickle (protocol 2+, first byte 0x80); text read as protocol 0
    # can look like a global ('c' + a line), which would name a module the file never had
    if pickled and (head.startswith(ZIP_MAGIC) or head[:1] == b"\x80"):
        return (
            f"{path} holds pickled Python objects (such as {pickled.group(1)}), not only tensors: rise-serve loads "
            "weights without running code from the file; save the weights alone with "
            "torch.save(model.state_dict(), path)"
        )
    if size == 0:
        return f"{path} is empty (0 bytes): the copy or download did not finish; copy it again"
    if head.startswith(ZIP_MAGIC) and "zip archive" not in str(error):
        import torch

        return f"{path} is a torch checkpoint that torch {torch.__version__} cannot read ({type(error).__name__})"
    if head.startswith(ZIP_MAGIC):
        return (
            f"{path} is a damaged or truncated torch checkpoint ({size} bytes; its zip archive is incomplete): "
            "copy it again and compare its size or sha256 with the original"
        )
    return f"{path} is not a torch checkpoint: it is {_content_kind(head)}"


def _content_kind(head: bytes) -> str:
    if head.startswith(b"\x93NUMPY"):
        return "a NumPy .npy array; RISE checkpoints are saved with torch.save"
    if head.startswith(b"version https://git-lfs"):
        return "a Git LFS pointer, not the weights: fetch them with `git lfs pull`"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return f"binary data of an unknown kind (first bytes {head[:8].hex(' ')})"
    if "\0" in text:
        return f"binary data of an unknown kind (first bytes {head[:8].hex(' ')})"
    if text.lstrip().lower().startswith(("<!doctype html", "<html")):
        return "a web page (HTML), e.g. a login or error page saved instead of the download"
    first_line = text.strip().splitlines()[0][:60] if text.strip() else ""
    return f"a text file (starting {first_line!r})"


def describe_content(path: Path, loaded: Any) -> str:
    """Why what `path` holds is not a bare state_dict (a mapping of names to tensors)."""
    import torch

    if not isinstance(loaded, Mapping):
        return f"{path} holds a {type(loaded).__name__}, not a state_dict (a mapping of parameter names to tensors)"
    others = [k for k, v in loaded.items() if not isinstance(v, torch.Tensor)]
    nested = [
        k
        for k in _STATE_DICT_KEYS
        if isinstance(loaded.get(k), Mapping) and any(isinstance(v, torch.Tensor) for v in loaded[k].values())
    ]
    shown = ", ".join(repr(k) for k in others[:6]) + (", ..." if len(others) > 6 else "")
    message = f"{path} is not a bare state_dict: besides tensors it holds {shown}"
    if nested:
        key = nested[0]
        message += (
            f"; it looks like a training checkpoint with the weights under {key!r}: save those alone with "
            f"torch.save(torch.load(path, weights_only=True)[{key!r}], 'policy.ckpt')"
        )
    return message
