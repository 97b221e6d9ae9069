"""Files written so that nothing the user had is lost: every output goes through a temporary file in
the same folder and a rename, and :func:`check_output` fails before any work when it could not."""

from __future__ import annotations

import os
import stat
import sys
import tempfile
from pathlib import Path

from bayescal.errors import InputError


def write_output(out, text) -> None:
    """Write ``text`` (str or an iterable of str chunks) atomically to ``out``, or to stdout when ``out`` is None."""
    if out:
        write_atomic(out, text)
        return
    for chunk in [text] if isinstance(text, str) else text:
        sys.stdout.write(chunk)


def write_atomic(path, text) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename.

    ``text`` is a str, bytes, or an iterable of str (or bytes) chunks, written as
    they come (memory stays at one chunk). Until the rename a file already at
    ``path`` is untouched, so an error or an interruption, even SIGKILL, leaves it
    as it was (at worst a hidden ``.NAME.*.tmp`` stays beside it). The new file
    gets the permissions of the one it replaces, or those a plain ``open`` gives.
    """
    path = Path(path)
    folder = _output_folder(path)
    fd, tmp = _temporary(path, folder)
    try:
        try:
            os.fchmod(fd, _mode_for(path))
        except OSError:
            pass
        with os.fdopen(fd, "wb") as f:
            for chunk in ([text] if isinstance(text, (str, bytes, bytearray)) else text):
                f.write(chunk.encode("utf-8") if isinstance(chunk, str) else chunk)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise InputError(f"could not write the file ({e.strerror or e}); a previous file there is unchanged",
                             path=path, hint="free some space or choose another --out") from None
        raise
    try:  # make the rename itself durable
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


def check_output(path, inputs=()) -> Path:
    """Fail early, before any work, when ``path`` cannot be written or is one of ``inputs``."""
    path = Path(path)
    for other in inputs:
        try:
            same = other is not None and path.exists() and os.path.samefile(path, other)
        except OSError:
            same = False
        if same:
            raise InputError("--out names an input file, which would be overwritten", path=path,
                             hint="choose another --out")
    fd, tmp = _temporary(path, _output_folder(path))
    os.close(fd)
    os.unlink(tmp)
    return path


def _output_folder(path: Path) -> Path:
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise InputError("is a folder", path=path, hint="give a file name, e.g. --out cal.json")
    if not folder.exists():
        raise InputError("the output folder does not exist", path=path, hint="create it or choose another --out")
    if not folder.is_dir():
        raise InputError(f"the output folder {folder} is a file, not a folder", path=path, hint="choose another --out")
    return folder


def _temporary(path: Path, folder: Path):
    try:
        return tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as e:
        raise InputError(f"cannot create a file in {folder} ({e.strerror or e})", path=path,
                         hint="choose a writable folder for --out") from None


def _mode_for(path: Path) -> int:
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        mask = os.umask(0o022)
        os.umask(mask)
        return 0o666 & ~mask


def write_atomic_with(path, write) -> Path:
    """Like :func:`write_atomic` for a library that writes a file itself: ``write(temporary_path)``
    writes it, then it is renamed onto ``path`` (Parquet tables, netCDF chains, …)."""
    path = Path(path)
    fd, tmp = _temporary(path, _output_folder(path))
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, _mode_for(path))
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path
