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
    _check_name_lengths(path, base, what, out)
    _check_free_space(base, what, out)
    for name in files:
        target = os.path.join(path, name)
        if os.path.isdir(target):
            raise OutputError(f"{what} {out!r} holds a directory {name!r} where the result file {name!r} goes")
    return path


def _check_name_lengths(path: str, base: str, what: str, out) -> None:
    """Refuse a name the file system would refuse only when the result is moved in."""
    try:
        name_max = os.pathconf(base, "PC_NAME_MAX")
        path_max = os.pathconf(base, "PC_PATH_MAX")
    except (OSError, ValueError):
        return
    for part in os.path.relpath(path, base).split(os.sep):
        if len(os.fsencode(part)) > name_max:
            raise OutputError(f"{what} {out!r}: the name {part[:40]!r}... is longer than {name_max} bytes")
    if len(os.fsencode(path)) + 64 > path_max:
        raise OutputError(f"{what} {out!r} is too long a path for this file system ({path_max} bytes)")


#: Results, plots and checkpoints of one command take a few MiB: a place with
#: less free space is refused before the work, not after it.
MIN_FREE_BYTES = 16 * 2**20


def _check_free_space(base: str, what: str, out) -> None:
    try:
        st = os.statvfs(base)
    except (OSError, AttributeError):
        return
    free = st.f_bavail * st.f_frsize
    if free < MIN_FREE_BYTES:
        raise OutputError(f"{what} {out!r} cannot be written ({base}: only {free // 1024} KiB free on its device)")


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
        tmp = tempfile.mkdtemp(prefix=".jaxflock-partial-", dir=parent)  # short: any valid --out name fits
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; the result gets the usual mode
    except OSError as err:
        _remove_empty(made)
        raise OutputError(f"{what} {out!r} cannot be written ({_describe(err)})") from None
    try:
        try:
            yield tmp
            _commit(tmp, path, out, what)
        except OSError as err:
            if not err.errno:
                raise
            raise OutputError(f"{what} {out!r} cannot be written ({_describe(err)})") from None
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
    pick a format from it still do); rename it into place on success.

    The temporary name is short (``.partial-XXXXXXXX.ext``), so a ``path``
    whose name is as long as the file system allows still works. A target
    that is not a regular file (``/dev/stdout``, ``/dev/full``, a pipe) is
    written directly: there is nothing to replace atomically."""
    path = os.fspath(path)
    if os.path.exists(path) and not os.path.isfile(path) and not os.path.isdir(path):
        with _naming(path):
            yield path
        return
    ext = os.path.splitext(path)[1]
    with _naming(path):
        fd, tmp = tempfile.mkstemp(prefix=".partial-", suffix=ext, dir=os.path.dirname(os.path.abspath(path)))
        os.close(fd)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; the result gets the usual mode
    try:
        with _naming(path):
            yield tmp
            os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@contextlib.contextmanager
def _naming(path: str):
    """An OSError while ``path`` is written (a failed ``write``: ENOSPC, EIO,
    which name no file, or one about the temporary file) names ``path``, so
    the one-line error says which file the user asked for."""
    try:
        yield
    except OSError as err:
        if not err.errno:
            raise
        raise OSError(err.errno, _describe(err), path) from None  # the user's name, never the temporary's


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


# ------------------------------------------------------------ one writer
LOCK_FILE = ".jaxflock.lock"


class RunLock:
    """An exclusive lock on a run directory, so one process writes it.

    ``fcntl.flock`` on ``DIR/.jaxflock.lock``: the kernel drops it when the
    holder exits however it exits (kill -9 included), so a stale file never
    blocks. A second writer gets an :class:`OutputError` naming the holder's
    pid. The file is removed on release; :func:`listing_without_lock` is
    what "is this directory empty" must look at meanwhile.
    """

    def __init__(self, directory: str):
        self.directory = directory
        self.file = os.path.join(directory, LOCK_FILE)
        self._fd: int | None = None

    def __enter__(self) -> "RunLock":
        import fcntl

        fd = os.open(self.file, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise OutputError(
                f"{self.directory!r} is being written by process {holder} (lock {self.file}); "
                "wait for it to finish or stop it"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        return self

    def __exit__(self, *exc) -> bool:
        if self._fd is not None:
            try:
                os.remove(self.file)
            except OSError:
                pass
            os.close(self._fd)  # closing releases the flock
            self._fd = None
        return False


def listing_without_lock(directory: str) -> list[str]:
    """``os.listdir`` less the run lock's file."""
    return [n for n in os.listdir(directory) if n != LOCK_FILE]
