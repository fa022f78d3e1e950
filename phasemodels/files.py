"""Writing files so that a failure never leaves a half-written file or replaces a good one."""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Callable


def write_atomically(path: Path, write: Callable[[Path], None]) -> Path:
    """``write(temporary)`` beside ``path``, then rename it into place; on failure remove it.

    The temporary file lives in the same directory (same file system, so the rename
    is atomic) and keeps the suffix, for writers that choose a format by it.
    """
    path = Path(path)
    temporary = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp{path.suffix}"
    try:
        write(temporary)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return path
