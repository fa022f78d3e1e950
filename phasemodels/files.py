"""Writing files so that a failure never leaves a half-written file or replaces a good one.

Every writer of the project (model files, segmentations, run logs, figures,
demonstrations, reports) goes through :func:`write_atomically`:

- the content is written to a temporary file beside the target and only then
  put in place, so a failure (or a signal) never leaves a half-written file;
- without ``overwrite`` the file is put in place by exclusive creation (a hard
  link of the temporary, which fails if the name exists), so of two writers
  racing for one path exactly one succeeds and the other gets
  :class:`FileExistsError`; nothing existing is ever replaced;
- the file gets the permissions of any new file of the user (``0o666`` less the
  umask), not the owner-only mode some writers give their temporaries.
"""

from __future__ import annotations

import errno
import os
import secrets
from pathlib import Path
from typing import Callable, Iterable

from phasemodels.exceptions import OutputExistsError, SameFileError

__all__ = ["OutputExistsError", "SameFileError", "check_not_an_input", "write_atomically"]


def check_not_an_input(output: str | os.PathLike, inputs: Iterable[str | os.PathLike]) -> None:
    """Refuse an ``output`` that is one of ``inputs`` (same file, whatever the spelling or link).

    ``--force`` replaces an existing output, never a file the command reads.
    """
    output = Path(output)
    if not output.exists():
        return
    for source in inputs:
        source = Path(source)
        try:
            same = source.exists() and os.path.samefile(output, source)
        except OSError:
            same = False
        if same:
            raise SameFileError(f"{output}: is also an input of this command ({source}); write the output elsewhere")


def _new_file_mode() -> int:
    """``0o666`` less the process's umask: the mode ``open()`` gives a new file."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def write_atomically(path: str | os.PathLike, write: Callable[[Path], None], overwrite: bool = False) -> Path:
    """``write(temporary)`` beside ``path``, then put it in place; on any failure remove it.

    Args:
        path: the file to write.
        write: writes the content to the path it is given (a temporary in the same
            directory that keeps ``path``'s suffix, for writers that choose a format by it).
        overwrite: replace an existing ``path`` (an atomic rename). Without it an
            existing ``path`` raises :class:`OutputExistsError`, also when another
            process creates it while ``write`` runs.

    Raises:
        OutputExistsError: ``path`` exists and ``overwrite`` is false.
        PermissionError, FileNotFoundError: the directory cannot be written or does not exist
            (the message names ``path``).
    """
    path = Path(path)
    if not overwrite and (path.exists() or path.is_symlink()):
        raise OutputExistsError(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: directory {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK | os.X_OK):
        raise PermissionError(f"{path}: directory {path.parent} is not writable")
    temporary = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp{path.suffix}"
    try:
        write(temporary)
        os.chmod(temporary, _new_file_mode())
        if overwrite:
            os.replace(temporary, path)
        else:
            _create_exclusively(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def _create_exclusively(temporary: Path, path: Path) -> None:
    """Give ``temporary``'s content the name ``path``, failing if ``path`` exists."""
    try:
        os.link(temporary, path)
        return
    except FileExistsError:
        raise OutputExistsError(path) from None
    except OSError as error:  # a file system without hard links: reserve the name, then rename over it
        if error.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK):
            raise
    try:
        os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    except FileExistsError:
        raise OutputExistsError(path) from None
    os.replace(temporary, path)
