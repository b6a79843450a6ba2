"""Output paths, checked before a command does its work, so a bad ``--out`` or ``--plot`` never
costs a finished run."""

from __future__ import annotations

import tempfile
from pathlib import Path


def make_out_dir(out, flag: str = "--out") -> Path:
    """``out`` as a created, writable directory; ValueError naming it when it is a file, cannot be
    made, or refuses a file (a read-only mount or directory): a probe file is written and removed."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{flag} {out} is a file, not a directory")
    missing = [d for d in (out, *out.parents) if not d.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{flag} {out}: cannot create the directory ({e.strerror or e})") from None
    try:
        with tempfile.TemporaryFile(dir=out, prefix=".pushjax-probe-"):
            pass
    except OSError as e:
        raise ValueError(f"{flag} {out}: cannot write into the directory ({e.strerror or e})") from None
    _CREATED.extend(missing)
    return out


_CREATED: list[Path] = []  # directories make_out_dir created, for remove_created_if_empty


def remove_created_if_empty() -> None:
    """Removes the directories that :func:`make_out_dir` created and that are still empty, so a
    command that fails before writing anything leaves no trace (a directory that held files before,
    or holds any now, stays)."""
    for d in sorted(_CREATED, key=lambda d: len(d.parts), reverse=True):  # innermost first
        try:
            d.rmdir()  # only an empty directory goes
        except OSError:
            pass
    _CREATED.clear()


def forget_created() -> None:
    """Forgets the directories :func:`make_out_dir` created (a command ended; they are its results)."""
    _CREATED.clear()


def check_out_file(path, flag: str = "--out") -> Path:
    """``path`` as a writable file path: its directory created, ValueError when it is a directory or
    its parent cannot be made."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a directory; give a file name")
    make_out_dir(path.parent, flag=f"{flag} {path}: its directory")
    return path
