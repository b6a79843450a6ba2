"""Loading the shared HMAC key from a file or an environment variable. The key is never printed:
errors name the file or variable, never its content."""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

MIN_KEY_BYTES = 16


class KeyConfigError(ValueError):
    """The configured key is missing, empty or too short."""


def check_key_bytes(key) -> None:
    """Raises :class:`KeyConfigError` unless ``key`` is None (no authentication) or bytes of at least
    ``MIN_KEY_BYTES``: an empty or short key in code that builds a sender or receiver directly would
    let anyone forge its packets."""
    if key is None:
        return
    if not isinstance(key, (bytes, bytearray)):
        raise KeyConfigError(f"key must be bytes or None, got {type(key).__name__}")
    if len(key) < MIN_KEY_BYTES:
        raise KeyConfigError(f"key holds {len(key)} bytes; a key needs at least {MIN_KEY_BYTES}")


def _shown(value: str) -> str:
    """``value`` quoted for an error message, unless it looks like a key pasted where a file or
    variable name belongs: one long word of key characters mixing letters and digits, with no '.'
    and no existing directory above it."""
    word = re.sub(r"[/+=_-]", "", value)
    keylike = (
        len(value) >= MIN_KEY_BYTES
        and "." not in value
        and word.isalnum()
        and any(c.isdigit() for c in word)
        and any(c.isalpha() for c in word)
    )
    if keylike and "/" in value and Path(value).parent.is_dir():
        keylike = False  # a real directory: a path with a mistyped file name
    return f"({len(value)} characters, not shown: it looks like a key itself)" if keylike else f"'{value}'"


def load_key(key_file: str | None = None, key_env: str | None = None, field: str = "key") -> bytes | None:
    """The key bytes, or ``None`` when neither source is configured (unauthenticated link).

    ``key_file``: path of a file whose content (surrounding whitespace stripped) is the key; on POSIX
    it must not be readable by group or others (``chmod 600``), as ssh asks of its keys.
    ``key_env``: name of an environment variable holding the key. At most one may be given; an
    empty string is refused rather than read as "no key" (omit the field or set it to null for an
    unauthenticated link); the key must hold at least ``MIN_KEY_BYTES`` bytes.
    """
    for name, value in (("key_file", key_file), ("key_env", key_env)):
        if value is not None and not (isinstance(value, str) and value.strip()):
            raise KeyConfigError(
                f"{field}.{name}: {value!r} is empty or not a string; omit it or set it "
                f"to null for an unauthenticated link"
            )
    if key_file and key_env:
        raise KeyConfigError(f"{field}: give key_file or key_env, not both")
    if key_file:
        path = Path(key_file)
        if not path.is_file():
            raise KeyConfigError(f"{field}.key_file: no such file {_shown(key_file)}")
        mode = path.stat().st_mode
        if os.name == "posix" and mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise KeyConfigError(
                f"{field}.key_file {_shown(key_file)} is open to group or others (mode "
                f"{stat.S_IMODE(mode):o}); restrict it with chmod 600"
            )
        try:
            key = path.read_bytes().strip()
        except OSError as e:
            raise KeyConfigError(f"{field}.key_file: cannot read {_shown(key_file)} ({e.strerror})") from None
        where = f"{field}.key_file {_shown(key_file)}"
    elif key_env:
        value = os.environ.get(key_env)
        if value is None:
            raise KeyConfigError(f"{field}.key_env: environment variable {_shown(key_env)} is not set")
        key = value.strip().encode()
        where = f"{field}.key_env {_shown(key_env)}"
    else:
        return None
    if len(key) < MIN_KEY_BYTES:
        raise KeyConfigError(f"{where} holds {len(key)} bytes; a key needs at least {MIN_KEY_BYTES}")
    return key
