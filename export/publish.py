"""Putting a finished bundle where it was asked for, without ever deleting what is not ours.

A bundle is written into a hidden folder beside its destination and only then moved into
place: a crash or a failed parity check mid-export leaves whatever was there before intact.
The destination may be new, an empty folder, or a bundle rise-export wrote (a manifest and the
files it lists, nothing else); anything else is refused before the export starts.
"""

from __future__ import annotations

import atexit
import ctypes
import errno
import json
import os
import shutil
import tempfile
import threading
from pathlib import Path

from .bundle import BUNDLE_FORMAT, MANIFEST

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2  # linux/fs.h: swap two paths in one step


class OutputInUse(ValueError):
    """The destination holds something rise-export did not write; it is left alone."""


def check_destination(out: Path) -> None:
    """Raise OutputInUse unless `out` is absent, an empty folder, or only a bundle's own files."""
    if out.is_symlink():
        raise OutputInUse(f"{out} is a symbolic link: give the folder it points to, or a new name")
    if not out.exists():
        _check_writable_parent(out)
        return
    if not out.is_dir():
        raise OutputInUse(f"{out} is a file, not a bundle folder: choose another --out (nothing was changed)")
    present = {p.name for p in out.iterdir()}
    if not present:
        return
    ours = _bundle_files(out)
    if ours is None:
        raise OutputInUse(
            f"{out} is not empty and is not a model bundle (no {BUNDLE_FORMAT} {MANIFEST}): rise-export replaces "
            "only bundles it wrote; choose a new or empty folder (nothing was changed)"
        )
    foreign = sorted(present - ours)
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        raise OutputInUse(
            f"{out} is a bundle but also holds files that are not part of it ({shown}): move them out or "
            "choose another folder (nothing was changed)"
        )


def _check_writable_parent(out: Path) -> None:
    """Before the slow part: the bundle's folder (and the work folder beside it) can be made."""
    ancestor = out.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputInUse(f"{ancestor} is a file, so {out} cannot be made: choose another --out (nothing was changed)")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise OutputInUse(f"cannot write in {ancestor}: choose an --out where you may write (nothing was changed)")


def _bundle_files(folder: Path) -> set[str] | None:
    """The names a bundle's manifest accounts for (itself included); None when it is no bundle of ours."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        return None
    files = manifest.get("files")
    return {MANIFEST, *files} if isinstance(files, dict) else {MANIFEST}


def work_folder(out: Path) -> Path:
    """A new hidden folder beside `out`, on the same file system, so the final move is a rename.

    Its name carries this process's id: a folder whose process is gone (killed, or a server
    stopped while its first start exported in the background) is removed by the next export to
    the same place, and this process removes its own unfinished ones when it exits.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_abandoned(out)
    work = Path(tempfile.mkdtemp(prefix=f"{_partial_prefix(out)}{os.getpid()}-", dir=out.parent))
    with _unfinished_lock:
        if not _unfinished:
            atexit.register(_remove_unfinished)
        _unfinished.add(work)
    return work


def finished(work: Path) -> None:
    """The export that made `work` (work_folder) moved it into place or removed it."""
    with _unfinished_lock:
        _unfinished.discard(work)


def remove_abandoned(out: Path) -> None:
    """Remove the work folders beside `out` (made by work_folder) whose exporting process is gone."""
    prefix = _partial_prefix(out)
    for folder in out.parent.iterdir():  # work_folder made the parent
        pid = folder.name.removeprefix(prefix).split("-", 1)[0]
        if folder.name.startswith(prefix) and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)


def _partial_prefix(out: Path) -> str:
    return f".{out.name}.partial-"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


_unfinished: set[Path] = set()  # work folders of exports still under way in this process
_unfinished_lock = threading.Lock()


def _remove_unfinished() -> None:
    """At exit: an export that did not finish (its thread dies with the process) leaves nothing."""
    with _unfinished_lock:
        left = list(_unfinished)
    for work in left:
        shutil.rmtree(work, ignore_errors=True)


def publish(work: Path, out: Path) -> None:
    """Move the finished `work` folder to `out`, replacing an empty folder or an old bundle there."""
    check_destination(out)  # again: the export took a while, and someone may have put files there
    work.chmod(0o755)  # mkdtemp makes it private; a served model is often read by another user
    if not out.exists():
        work.rename(out)
        return
    if _exchange(work, out):
        shutil.rmtree(work)  # now the old bundle (or the empty folder)
        return
    # No atomic swap here (not Linux, or a file system without it): step the old one aside first.
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    out.rename(old / out.name)
    work.rename(out)
    shutil.rmtree(old)


def _exchange(a: Path, b: Path) -> bool:
    """renameat2(RENAME_EXCHANGE): True once swapped, False where the system cannot."""
    renameat2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if renameat2 is None:
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))
