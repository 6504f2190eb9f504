"""Output paths checked before any long work: a replay must not run for a minute and then
fail to write its result."""

from __future__ import annotations

import os
from pathlib import Path

from grass_sim.errors import OutputError


def check_writable(path: str | os.PathLike, what: str) -> Path:
    """Make sure a file can be written at `path`, creating its missing parent folders.

    Args:
        path: The file to be written later.
        what: What the file is, for the message (e.g. '--png').

    Returns:
        The path.

    Raises:
        OutputError: The path is a folder, a parent cannot be created, or the folder is not
            writable (one line naming the path and the reason).
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f'{what}: {path} is a folder, not a file')
    parent = path.parent
    for folder in (parent, *parent.parents):
        if folder.exists():
            if not folder.is_dir():
                raise OutputError(f'{what}: cannot write {path}: {folder} is a file, '
                                  'not a folder')
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f'{what}: cannot create the folder {parent}: '
                          f'{exc.strerror or exc}') from None
    # Try it rather than ask os.access: root passes every permission check but not a
    # read-only file system or /proc. A file made for the test is removed again.
    existed = path.exists()
    try:
        with open(path, 'ab'):
            pass
    except OSError as exc:
        raise OutputError(f'{what}: cannot write {path}: {exc.strerror or exc}') from None
    if not existed:
        path.unlink(missing_ok=True)
    return path
