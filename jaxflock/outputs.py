"""Output directories written atomically: a result lands whole or not at all.

Commands write into a hidden temporary sibling of ``--out`` and move it into
place only when everything is written: an ``--out`` that did not exist is
renamed into place in one step; into an existing directory each file is
moved with ``os.replace`` (atomic per file) after every target was checked.
An error or an interrupt before that leaves ``--out`` as it was.

:func:`check_output_dir` runs before any work, so a bad ``--out`` (an
existing file, an unwritable or read-only place, a directory where a result
file must go) is refused before a simulation spends minutes.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from typing import Iterable, Iterator


class OutputError(ValueError):
    """An output path that cannot be written (the message names it)."""


def _describe(err: OSError) -> str:
    if err.errno == errno.EROFS:
        return "read-only file system"
    if err.errno in (errno.EACCES, errno.EPERM):
        return "permission denied"
    if err.errno == errno.ENOSPC:
        return "no space left on the device"
    return err.strerror or str(err)


def _existing_ancestor(path: str) -> str:
    path = os.path.abspath(path)
    while not os.path.exists(path):
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return path


def check_output_dir(out: str, files: Iterable[str] = (), what: str = "--out") -> str:
    """Check that ``out`` can hold ``files``; return its absolute path.

    Raises:
      OutputError: ``out`` is a file, lies under a file, cannot be created
        or written (permissions, read-only file system), or one of ``files``
        exists there as a directory.
    """
    if not isinstance(out, (str, os.PathLike)) or not str(out):
        raise OutputError(f"{what} must be a directory path, got {out!r}")
    path = os.path.abspath(os.fspath(out))
    if os.path.exists(path) and not os.path.isdir(path):
        raise OutputError(f"{what} {out!r} is an existing file, not a directory")
    base = _existing_ancestor(path)
    if not os.path.isdir(base):
        raise OutputError(f"{what} {out!r} lies under {base!r}, which is a file")
    # probe the place for real: permission bits say nothing under root or on a read-only mount
    try:
        fd, probe = tempfile.mkstemp(prefix=".jaxflock-probe-", dir=base)
        os.close(fd)
        os.remove(probe)
    except OSError as err:
        raise OutputError(f"{what} {out!r} cannot be written ({base}: {_describe(err)})") from None
    for name in files:
        target = os.path.join(path, name)
        if os.path.isdir(target):
            raise OutputError(f"{what} {out!r} holds a directory {name!r} where the result file {name!r} goes")
    return path


def check_output_file(file: str, what: str) -> str:
    """Check that ``file`` can be written (not a directory, its folder writable)."""
    path = os.path.abspath(os.fspath(file))
    if os.path.isdir(path):
        raise OutputError(f"{what} {file!r} is a directory, not a file")
    check_output_dir(os.path.dirname(path), what=f"{what} {file!r}: folder")
    return path


@contextlib.contextmanager
def staged_output(out: str, what: str = "--out") -> Iterator[str]:
    """Yield a temporary directory; on success move its contents into ``out``.

    On an exception (or KeyboardInterrupt) the temporary directory is removed
    and ``out`` is left untouched.
    """
    path = check_output_dir(out, what=what)
    parent = os.path.dirname(path)
    made = _missing_dirs(parent)
    try:
        os.makedirs(parent, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.partial-", dir=parent)
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; the result gets the usual mode
    except OSError as err:
        _remove_empty(made)
        raise OutputError(f"{what} {out!r} cannot be written ({_describe(err)})") from None
    try:
        yield tmp
        _commit(tmp, path, out, what)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(made)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _missing_dirs(path: str) -> list[str]:
    """The directories ``os.makedirs(path)`` would create, deepest first."""
    missing = []
    while not os.path.exists(path):
        missing.append(path)
        up = os.path.dirname(path)
        if up == path:
            break
        path = up
    return missing


def _remove_empty(dirs: list[str]) -> None:
    for d in dirs:
        try:
            os.rmdir(d)
        except OSError:
            pass


def _commit(tmp: str, path: str, out: str, what: str) -> None:
    try:
        if not os.path.exists(path):
            os.rename(tmp, path)
            return
        names = sorted(os.listdir(tmp))
        for name in names:
            target = os.path.join(path, name)
            if os.path.isdir(target) and not os.path.isdir(os.path.join(tmp, name)):
                raise OutputError(f"{what} {out!r} holds a directory {name!r} where the result file {name!r} goes")
        for name in names:
            src, target = os.path.join(tmp, name), os.path.join(path, name)
            if os.path.isdir(src):
                shutil.rmtree(target, ignore_errors=True)
            os.replace(src, target)
        os.rmdir(tmp)
    except OSError as err:
        raise OutputError(f"{what} {out!r} cannot be written ({_describe(err)})") from None


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
    """Yield a temporary sibling of ``path`` (same extension, so writers that
    pick a format from it still do); rename it into place on success."""
    root, ext = os.path.splitext(os.fspath(path))
    tmp = f"{root}.partial-{os.getpid()}{ext}"
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@contextlib.contextmanager
def atomic_file(path: str, newline: str | None = None):
    """``open(path, "w")`` that leaves the old file (or none) until the block ends without error."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline=newline) as fh:
            yield fh


def write_json(path: str, obj, indent: int | None = 1) -> None:
    """JSON into ``path`` atomically."""
    import json

    with atomic_file(path) as fh:
        json.dump(obj, fh, indent=indent)
