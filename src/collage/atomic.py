"""Write-then-rename helpers: an interrupted write never leaves a file that looks complete.

Temporary names carry their writer (`.<name>.<host>_<boot>_<pid>.<random>.partial`), so a
temporary whose writer was killed (kill -9, power) is recognised and removed by the next
writer into the same folder; temporaries of writers on other machines (shared storage) or
still alive are never touched. A full disk is one `UserError` line naming the file, and
JSON is written without NaN or infinity (which are not JSON).
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import math
import os
import re
import shutil
import signal
import socket
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

from collage.errors import UserError

log = logging.getLogger(__name__)

# errno values that mean "the disk (or the quota, or the file size limit) is full".
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
_DISK_FULL_TEXT = ("no space left on device", "disk quota exceeded", "file too large")
_PARTIAL = re.compile(
    r"^\.(?P<name>.+)\.(?P<host>[A-Za-z0-9-]+)_(?P<boot>[0-9a-f]{8})_(?P<pid>\d+)"
    r"\.[A-Za-z0-9_]+\.partial$"
)


def _unwritable(path: Path, err: OSError) -> UserError:
    if is_disk_full(err):
        return disk_full_error(path, err)
    blocker = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), None)
    why = f"{blocker} is a file, not a folder" if blocker else (err.strerror or str(err))
    return UserError(f"{path}: cannot write here ({why})")


# --------------------------------------------------------------------------- disk full


def is_disk_full(err: BaseException) -> bool:
    """Whether `err` says the disk, a quota or the file size limit is exhausted."""
    if isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS:
        return True
    text = str(err).lower()
    return isinstance(err, OSError | RuntimeError) and any(t in text for t in _DISK_FULL_TEXT)


def free_bytes(path: str | os.PathLike[str]) -> int | None:
    """Free bytes on the filesystem holding `path` (or its nearest existing parent)."""
    p = Path(path)
    place = next((q for q in (p, *p.parents) if q.exists()), None)
    try:
        return shutil.disk_usage(place or ".").free
    except OSError:
        return None


def file_size_limit() -> str:
    """What stopped a write with EFBIG: this process's file size limit (`ulimit -f`),
    or, when that is unlimited, the file system's largest file."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    if soft == resource.RLIM_INFINITY:
        return "the file system's largest file size was reached"
    return f"the file size limit of this process was reached ({_size(soft)}, `ulimit -f`)"


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return f"{n} B"


def disk_full_error(
    path: str | os.PathLike[str], err: BaseException | None = None, *, shown: str | None = None
) -> UserError:
    """The one line for a write that ran out of space (nothing was left behind)."""
    why = "no space left on device"
    if isinstance(err, OSError) and err.errno == errno.EDQUOT:
        why = "disk quota exceeded"
    elif (isinstance(err, OSError) and err.errno == errno.EFBIG) or (
        err is not None and "file too large" in str(err).lower()
    ):
        # Not the disk: free space is beside the point.
        return UserError(
            f"{shown or path}: cannot write: {file_size_limit()} (nothing was "
            "written; raise the limit, or write somewhere that allows it)"
        )
    free = free_bytes(Path(path).parent)
    where = f"; {_size(free)} free there" if free is not None else ""
    return UserError(
        f"{shown or path}: cannot write: {why}{where} (nothing was written; "
        "free space and run again)"
    )


@contextlib.contextmanager
def disk_full_as_user_error(
    path: str | os.PathLike[str], *, shown: str | None = None
) -> Iterator[None]:
    """Turn a full disk inside the block into `disk_full_error(path)`."""
    try:
        yield
    except (OSError, RuntimeError) as err:
        if is_disk_full(err):
            raise disk_full_error(path, err, shown=shown) from None
        raise


class DeferredErrorFile(io.RawIOBase):
    """A file for libraries that cannot survive a failed write (HDF5).

    HDF5 buffers chunks and metadata and writes them when objects close; a write that fails
    there (a full disk) leaves its objects half destroyed, and closing the file afterwards
    crashes the process (seen: SIGSEGV in H5D__flush_all_cb with HDF5 2.0). This file
    never fails a write: the first error is kept in `error` and later writes go to a small
    in-memory overlay (so HDF5 reads back what it wrote), the caller stops early, closes
    the library's file normally, and then reports `error` and deletes the file.
    """

    OVERLAY_LIMIT = 256 << 20

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__()
        self.path = Path(path)
        self._f = open(self.path, "w+b", buffering=0)  # noqa: SIM115 (closed in close())
        self.error: OSError | None = None
        self._overlay: list[tuple[int, bytes]] = []
        self._overlay_bytes = 0
        self._pos = 0
        self._size = 0

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        if whence == 0:
            self._pos = offset
        elif whence == 1:
            self._pos += offset
        else:
            self._pos = self._size + offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def readinto(self, buffer: Any) -> int:
        view = memoryview(buffer).cast("B")
        n = os.preadv(self._f.fileno(), [view], self._pos) if len(view) else 0
        if self._overlay:
            lo, hi = self._pos, self._pos + len(view)
            for off, data in self._overlay:  # later writes win: apply in order
                a, b = max(lo, off), min(hi, off + len(data))
                if a < b:
                    view[a - lo : b - lo] = data[a - off : b - off]
                    n = max(n, b - lo)
        self._pos += n
        return n

    def write(self, data: Any) -> int:
        raw = bytes(data)
        if self.error is None:
            try:
                written = os.pwrite(self._f.fileno(), raw, self._pos)
                while written < len(raw):
                    written += os.pwrite(self._f.fileno(), raw[written:], self._pos + written)
            except OSError as err:
                self.error = err
        if self.error is not None and self._overlay_bytes < self.OVERLAY_LIMIT:
            self._overlay.append((self._pos, raw))
            self._overlay_bytes += len(raw)
        self._pos += len(raw)
        self._size = max(self._size, self._pos)
        return len(raw)

    def truncate(self, size: int | None = None) -> int:
        size = self._pos if size is None else size
        if self.error is None:
            try:
                os.ftruncate(self._f.fileno(), size)
            except OSError as err:
                self.error = err
        self._size = size
        return size

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        if self.error is None:
            try:
                os.fsync(self._f.fileno())
            except OSError as err:
                self.error = err

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
        super().close()


# --------------------------------------------------------------------------- partials


@lru_cache(maxsize=1)
def _host_and_boot() -> tuple[str, str]:
    host = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:40] or "host"
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip().replace("-", "")
    except OSError:
        boot = ""
    return host, (boot + "0" * 8)[:8]


def writer_tag() -> str:
    """`<host>_<boot>_<pid>` of this process, as temporary names carry it."""
    host, boot = _host_and_boot()
    return f"{host}_{boot}_{os.getpid()}"


def partial_prefix(name: str) -> str:
    """Prefix of a temporary for the final name `name` (then a random part, `.partial`)."""
    return f".{name}.{writer_tag()}."


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def stale_partials(folder: str | os.PathLike[str]) -> list[Path]:
    """Temporaries in `folder` whose writer is gone: written on this machine since its last
    boot by a process that no longer exists. Others' (another host or boot) are kept:
    on shared storage their writer may still be running."""
    host, boot = _host_and_boot()
    out = []
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    for name in names:
        m = _PARTIAL.match(name)
        if m and m["host"] == host and m["boot"] == boot and not _pid_alive(int(m["pid"])):
            out.append(Path(folder) / name)
    return out


def remove_stale_partials(folder: str | os.PathLike[str]) -> list[Path]:
    """Delete `stale_partials(folder)`; returns what was removed."""
    removed = []
    for p in stale_partials(folder):
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        except OSError as err:  # raced with another cleaner, or not ours to delete
            log.debug("%s: not removed (%s)", p, err)
            continue
        log.info("removed %s (left by a writer that is gone)", p)
        removed.append(p)
    return removed


# --------------------------------------------------------------------------- locations


def make_dir(path: str | os.PathLike[str]) -> Path:
    """`mkdir -p path`; a place that cannot hold a folder is a `UserError`."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise _unwritable(path, err) from err
    return path


def check_output(dst: str | os.PathLike[str], *, overwrite: bool = False) -> None:
    """Fail early, before any work, when `dst` could not be written as a new file."""
    dst = Path(dst)
    if dst.is_dir():
        raise UserError(f"{dst}: is a folder, expected a file path")
    if dst.exists() and not overwrite:
        raise UserError(f"{dst}: already exists (pass --overwrite to replace it)")
    check_dir_location(dst.parent, shown=dst)


def check_dir_location(path: str | os.PathLike[str], *, shown: object = None) -> None:
    """Fail early when the folder `path` could not be created or written into."""
    path = Path(path)
    place = next((p for p in (path, *path.parents) if p.exists()), Path("."))
    if not place.is_dir():
        raise UserError(f"{shown or path}: cannot write here ({place} is a file, not a folder)")
    if not os.access(place, os.W_OK | os.X_OK):
        raise UserError(f"{shown or path}: cannot write here ({place} is not writable)")


def _tmp_sibling(dst: Path, *, directory: bool = False) -> Path:
    """A new temporary file (or folder) beside `dst`; an unwritable place is a `UserError`."""
    # Same directory as the destination so the final rename is atomic (same filesystem).
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(dst.parent)
        prefix = partial_prefix(dst.name)
        if directory:
            tmp = tempfile.mkdtemp(prefix=prefix, suffix=".partial", dir=dst.parent)
            os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 would outlive the rename
            return Path(tmp)
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=".partial", dir=dst.parent)
    except OSError as err:
        raise _unwritable(dst, err) from err
    os.close(fd)
    os.chmod(name, 0o666 & ~_umask())  # as open() would make it, not mkstemp's 0600
    return Path(name)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _check_new(dst: Path, overwrite: bool) -> None:
    if dst.is_dir():
        raise UserError(f"{dst}: is a folder, expected a file path")
    if dst.exists() and not overwrite:
        raise UserError(f"{dst}: already exists (refusing to overwrite)")


@contextlib.contextmanager
def atomic_file(dst: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to `dst`; rename it to `dst` when the block succeeds.

    On any exception the temporary file is removed and `dst` is untouched; a full disk
    becomes one `UserError` line. Unless `overwrite` is set, an existing `dst` is a
    `UserError` (nothing a user made is silently replaced).
    """
    with atomic_files([dst], overwrite=overwrite) as (tmp,):
        yield tmp


@contextlib.contextmanager
def atomic_files(
    dsts: Sequence[str | os.PathLike[str]], *, overwrite: bool = False
) -> Iterator[tuple[Path, ...]]:
    """Outputs that belong together: one temporary per destination, renamed only when the
    whole block succeeds, in the order given (put the file that marks completion last:
    a reader that finds it finds the others)."""
    paths = [Path(d) for d in dsts]
    for dst in paths:
        _check_new(dst, overwrite)
    tmps: list[Path] = []
    try:
        for dst in paths:
            tmps.append(_tmp_sibling(dst))
        try:
            with disk_full_as_user_error(paths[0], shown=", ".join(str(p) for p in paths)):
                yield tuple(tmps)
        except UserError as err:
            # A writer told to write into one of our temporaries names it (or its own
            # temporary beside it): name the destination instead.
            text = str(err)
            for tmp, dst in zip(tmps, paths, strict=True):
                own = re.escape(str(tmp.parent / f".{tmp.name}.")) + r"[^\s:]*\.partial"
                text = re.sub(own, lambda _, d=dst: str(d), text)  # type: ignore[misc]
                text = text.replace(str(tmp), str(dst))
            if text == str(err):
                raise
            raise UserError(text) from None
        for tmp, dst in zip(tmps, paths, strict=True):
            os.replace(tmp, dst)
    finally:
        for tmp in tmps:
            if tmp.exists():
                tmp.unlink()


@contextlib.contextmanager
def atomic_dir(dst: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Like `atomic_file` for a directory: build it under a temporary name, then rename."""
    dst = Path(dst)
    if dst.exists() and not dst.is_dir():
        raise UserError(f"{dst}: is a file, expected a folder path")
    if dst.exists() and not overwrite:
        raise UserError(f"{dst}: already exists (refusing to overwrite)")
    tmp = _tmp_sibling(dst, directory=True)
    try:
        with disk_full_as_user_error(dst):
            yield tmp
        if dst.exists():
            old = dst.with_name(f".{dst.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(dst, old)
            os.replace(tmp, dst)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dst)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def signals_deferred() -> Iterator[Callable[[], None]]:
    """Ctrl-C (SIGINT) and SIGTERM only noted while the block runs; the block calls the
    yielded `check` at points where stopping is safe, which then runs the handler that
    was there before (or raises `KeyboardInterrupt`) once a signal came; the block's end
    does, for one after the last check. An ignored signal (a pool worker's SIGINT) stays
    ignored.

    For writers whose library calls back into Python (h5py writing through
    `DeferredErrorFile`): an exception raised from a signal handler inside such a callback
    unwinds through C code that does not expect it, and closing the file then crashed
    (rc -11). Deferred, the file is closed normally and the `atomic_file` around the
    block removes the temporary: nothing is left behind.
    """
    got: list[int] = []
    previous: dict[int, Any] = {}

    def check() -> None:
        if not got:
            return
        # The handler that was there decides (the CLI's SIGTERM handler and Python's
        # Ctrl-C handler raise KeyboardInterrupt, a stage worker's exits); else stop.
        handler = previous.get(got[0])
        if callable(handler):
            handler(got[0], None)
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield check  # signals are delivered to the main thread only: nothing to defer
        return
    for s in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(s) is not signal.SIG_IGN:  # an ignored signal stays ignored
            previous[s] = signal.signal(s, lambda signum, _frame: got.append(signum))
    try:
        yield check
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    check()


# --------------------------------------------------------------------------- JSON


def _non_finite_path(obj: Any, where: str = "") -> str | None:
    """The key path of the first NaN/inf inside `obj`, else None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else (where or "(value)")
    if isinstance(obj, dict):
        for k, v in obj.items():
            if (found := _non_finite_path(v, f"{where}.{k}" if where else str(k))) is not None:
                return found
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            if (found := _non_finite_path(v, f"{where}[{i}]")) is not None:
                return found
    return None


def dumps_json(obj: Any, *, what: str = "JSON", **kwargs: Any) -> str:
    """`json.dumps` that refuses NaN and infinity (not JSON; a sign of a broken run) with a
    `UserError` naming the key, instead of writing `NaN` tokens."""
    try:
        return json.dumps(obj, allow_nan=False, **kwargs)
    except ValueError as err:
        if "Out of range float" not in str(err):
            raise
        where = _non_finite_path(obj) or "a value"
        raise UserError(f"{what}: not written: {where} is not a finite number") from None


def write_json(
    path: str | os.PathLike[str],
    obj: Any,
    *,
    overwrite: bool = False,
    indent: int | None = 1,
    sort_keys: bool = False,
) -> Path:
    """Write `obj` as JSON atomically (refusing NaN/inf; see `dumps_json`)."""
    text = dumps_json(obj, what=str(path), indent=indent, sort_keys=sort_keys) + "\n"
    with atomic_file(path, overwrite=overwrite) as tmp:
        tmp.write_text(text)
    return Path(path)


def save_torch(obj: Any, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """`torch.save` atomically and reproducibly.

    torch names the records inside its zip after the file it writes; saving straight
    into a random temporary name would put that name into the bytes. Saving into memory
    first gives the same bytes for the same object wherever it goes.
    """
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    with atomic_file(path, overwrite=overwrite) as tmp:
        tmp.write_bytes(buf.getbuffer())
    return Path(path)
