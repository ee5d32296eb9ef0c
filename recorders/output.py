"""One writer's exclusive hold on an output file: lock it, write beside it, publish by atomic rename.

Every file this project writes (the MCAP record, the .rrd view) goes through `OutputFile`, so one
rule holds for all of them: **only the process holding the lock on the file now at PATH may
replace PATH, and it does so by renaming a complete new file over it** -- never by truncating a
file that someone may be writing or reading.

    out = OutputFile.create(path)            # or create(path, force=True), or replace(path)
    out.write(b"...")                        # goes to a hidden file beside path: .NAME.<random>.tmp
    out.publish()                            # now it is `path` (atomically); writing continues
    out.write(b"...")                        # into the same open file
    out.close()                              # fsync, unlock; a file never published is removed

* `create(path)`: a new file. `path` must not exist (`OutputExists`); `publish()` links the file
  at `path` without ever replacing anything (a file created there meanwhile: `OutputExists`).
* `create(path, force=True)`: as above when `path` does not exist; otherwise `replace(path)`.
* `replace(path)`: `path` exists and nobody holds it (else `OutputBusy`): its lock is taken
  at once and kept until `close()`, and `original` reads it meanwhile; `publish()` renames the
  new file over it (the old file's readers keep reading the old data).
* Symbolic links are never written through: a link at `path` is itself replaced by the new
  file (the file it points to stays as it was); a link to nothing counts as existing for
  `create(path)` and is replaced by `create(path, force=True)`.
* Locks are `fcntl.flock(LOCK_EX | LOCK_NB)` on the file itself: advisory, taken by every writer
  of this project and by none of its readers, released by the kernel when the process dies (kill
  -9 leaves no stale lock). After taking the lock on an existing file, `replace` checks that the
  file is still the one at `path` (a writer that renamed a new file over it in between would
  otherwise be overlooked) and retries. The new file is created by the first write (a crash
  before it leaves nothing behind) and locked before it appears at `path`.
* Durability: `publish()` fsyncs the new file, renames it and fsyncs the directory; `sync()` is
  an fsync; `close()` syncs a published file before closing it. What is written between two
  syncs may be lost on a power failure (not on a crash: the kernel has it).
* Every write is checked: `write()` writes all bytes or raises OSError (ENOSPC, EFBIG, EIO ...).

Non-regular files (FIFOs, devices, directories) are refused at `path`; names longer than the
file system allows are refused before anything is created. Without `fcntl` (not POSIX) the
locks are no-ops.
"""

from __future__ import annotations

import errno
import os
import secrets
import stat
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None


class OutputExists(FileExistsError):
    """`path` exists (or is not a regular file) and may not be replaced; the message is one line."""


class OutputBusy(OutputExists):
    """`path` is held by another writer (a running `gaps train`, `to-rerun`, resume ...)."""


def _lock(fd: int) -> bool:
    if fcntl is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def check_name(path: Path) -> None:
    """OSError(ENAMETOOLONG) when the file system cannot hold `path`'s name (checked before creating anything)."""
    parent = path.parent
    try:
        name_max = os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    if len(os.fsencode(path.name)) > name_max:
        raise OSError(errno.ENAMETOOLONG, f"file name longer than {name_max} bytes", str(path))


def _open_locked_original(path: Path):
    """A read-only file object on the regular file at `path`, exclusively locked; None if there is none."""
    for _ in range(20):
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        except FileNotFoundError:
            return None
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                kind = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file"
                raise OutputExists(f"{path} is {kind}; refusing to replace it")
            if not _lock(fd):
                raise OutputBusy(f"{path} is being written by another process; refusing to replace it")
            try:
                now = os.stat(path)
            except FileNotFoundError:
                now = None
            if now is not None and (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino):
                if fcntl is not None:
                    fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
                return os.fdopen(fd, "rb")
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)  # replaced between open and lock: look again at what is there now
    raise OutputBusy(f"{path} keeps being replaced by another process; refusing to replace it")


def _temp_prefix(path: Path) -> str:
    return f".{path.name[:100]}."


_TMPFILE_WORKS: dict[str, bool] = {}  # folder -> whether O_TMPFILE + link works there


def _new_locked_file(folder: Path) -> int | None:
    """A new, locked file without a name in `folder` (Linux O_TMPFILE; linked to its name by the
    caller through /proc/self/fd), or None where that does not work (then the caller creates the
    named file and locks it right after)."""
    if fcntl is None or not hasattr(os, "O_TMPFILE") or not os.path.isdir("/proc/self/fd"):
        return None
    try:
        fd = os.open(folder, os.O_TMPFILE | os.O_WRONLY | getattr(os, "O_CLOEXEC", 0), 0o666)
    except OSError:  # (a file system without O_TMPFILE: EOPNOTSUPP, EISDIR ...)
        _TMPFILE_WORKS[str(folder)] = False
        return None
    _lock(fd)
    _TMPFILE_WORKS[str(folder)] = True
    return fd


def _link_unnamed(fd: int, path: Path) -> None:
    """Give the O_TMPFILE file `fd` the name `path` (linkat(..., AT_SYMLINK_FOLLOW): os.link uses
    linkat only with a directory descriptor)."""
    folder = os.open(path.parent, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        os.link(f"/proc/self/fd/{fd}", path.name, dst_dir_fd=folder, follow_symlinks=True)
    finally:
        os.close(folder)


def remove_stale_temporaries(path: Path, keep: Path | None = None) -> list[Path]:
    """Remove the temporary files of `path` (.NAME.<8 hex>.tmp beside it) that no writer holds:
    each is locked by its writer until it is published or removed, so one nobody holds was left by
    a writer that died. Returns what was removed."""
    prefix = _temp_prefix(path)
    removed = []
    try:
        names = os.listdir(path.parent)
    except OSError:
        return removed
    for name in names:
        middle = name[len(prefix):-len(".tmp")]
        if not (name.startswith(prefix) and name.endswith(".tmp") and len(middle) == 8
                and all(c in "0123456789abcdef" for c in middle)):
            continue
        temp = path.with_name(name)
        if keep is not None and temp == keep:
            continue
        try:
            fd = os.open(temp, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            continue
        try:
            st = os.fstat(fd)
            if stat.S_ISREG(st.st_mode) and fcntl is not None and _lock(fd):
                now = os.stat(temp, follow_symlinks=False)
                if (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino):
                    os.unlink(temp)
                    removed.append(temp)
        except OSError:
            pass
        finally:
            os.close(fd)
    return removed


class OutputFile:
    """A file being written by this process, published at `path` when the caller decides (see the module doc)."""

    def __init__(self, path: Path, original) -> None:
        self.path = path
        self.original = original  # read-only, locked file object of the file being replaced (or None)
        self.published = False
        self.position = 0  # bytes written so far
        self.temp_path: Path | None = None  # the new file until it is published (created by the first write)
        self._fd = -1
        self._closed = False
        self._over_link = False  # publish() renames over a dangling symbolic link at `path`

    def _file(self) -> int:
        """The new file's descriptor; it is created (beside `path`, locked) on first use."""
        if self._fd >= 0:
            return self._fd
        if self._closed:
            raise ValueError(f"{self.path}: the output is closed")
        locked_first = _new_locked_file(self.path.parent)  # (Linux: locked before it has a name)
        try:
            for _ in range(100):
                temp = self.path.with_name(f"{_temp_prefix(self.path)}{secrets.token_hex(4)}.tmp")
                if locked_first is not None:
                    try:
                        _link_unnamed(locked_first, temp)
                    except FileExistsError:
                        continue
                    except OSError:  # (e.g. no linkat through /proc here): the named way
                        _TMPFILE_WORKS[str(self.path.parent)] = False
                        os.close(locked_first)
                        locked_first = None
                        continue
                    fd, locked_first = locked_first, None
                else:
                    try:
                        fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
                    except FileExistsError:
                        continue
                    _lock(fd)  # new and not yet visible at `path`: nobody else can hold it
                self._fd, self.temp_path = fd, temp
                break
            else:  # pragma: no cover
                raise OSError(errno.EEXIST, "no free temporary name", str(self.path.parent))
        finally:
            if locked_first is not None:
                os.close(locked_first)
        # Temporary files of `path` that nobody holds were left by a writer that died (kill -9):
        # ours to remove. A live writer holds the lock on its temporary file, which it takes
        # before the file has a name (O_TMPFILE), or -- without O_TMPFILE -- right after; there
        # the others are removed only while we hold the lock on the file at `path` itself.
        if _TMPFILE_WORKS.get(str(self.path.parent), False) or self.original is not None:
            remove_stale_temporaries(self.path, keep=self.temp_path)
        return self._fd

    @classmethod
    def create(cls, path: str | os.PathLike, *, force: bool = False) -> "OutputFile":
        path = Path(path)
        check_name(path)
        if force:
            return cls.replace(path, missing_ok=True)
        if os.path.isdir(path):  # (--force cannot help: a folder is never replaced)
            raise OutputExists(f"{path} is a directory; give a file name")
        if os.path.islink(path) and not os.path.exists(path):
            raise OutputExists(f"{path} is a symbolic link to a missing file; refusing to replace it (use --force)")
        if os.path.lexists(path):
            raise OutputExists(f"{path} exists; refusing to overwrite it (use --force)")
        return cls(path, None)

    @classmethod
    def replace(cls, path: str | os.PathLike, *, missing_ok: bool = False) -> "OutputFile":
        path = Path(path)
        check_name(path)
        original = _open_locked_original(path)
        if original is None and not missing_ok:
            raise FileNotFoundError(errno.ENOENT, "no such file", str(path))
        try:
            out = cls(path, original)
            out._over_link = original is None and os.path.islink(path)  # a dangling link: replaced, never followed
            return out
        except BaseException:
            if original is not None:
                original.close()
            raise

    # -- writing -------------------------------------------------------------------------------

    def fileno(self) -> int:
        return self._file()

    def write(self, data) -> None:
        """Write every byte of `data` (bytes, or a list of bytes written as one) or raise OSError."""
        fd = self._file()
        if isinstance(data, list):
            total = sum(map(len, data))
            n = os.writev(fd, data) if hasattr(os, "writev") and len(data) < 1024 else 0
            self.position += n
            if n == total:
                return
            data = b"".join(data)[n:]  # a short write (a full disk, a signal): the rest one by one
        view = memoryview(data).cast("B")
        while view:
            n = os.write(fd, view)
            if n <= 0:  # pragma: no cover - regular files write something or raise
                raise OSError(errno.EIO, "write wrote nothing", str(self.path))
            view = view[n:]
            self.position += n

    def sync(self) -> None:
        os.fsync(self._file())

    def publish(self) -> None:
        """Make the file appear at `path` atomically (see the module doc); a no-op once published."""
        if self.published:
            return
        self.sync()
        temp = self.temp_path
        if self.original is not None or self._over_link:
            os.replace(temp, self.path)  # over the file whose lock we hold (or over a link to nothing)
        else:
            try:
                os.link(temp, self.path)  # fails rather than replace what is there
            except FileExistsError:
                raise OutputExists(f"{self.path} was created by another process meanwhile; "
                                   f"refusing to overwrite it") from None
            except OSError as e:
                if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS, errno.EXDEV):
                    raise
                if os.path.lexists(self.path):  # no hard links here: check, then rename (a small race)
                    raise OutputExists(f"{self.path} exists; refusing to overwrite it") from None
                os.replace(temp, self.path)
            else:
                os.unlink(temp)
        self.published, self.temp_path = True, None
        _sync_directory(self.path.parent)

    def close(self) -> None:
        """Sync and close; release the locks. A file that was never published is removed."""
        if self._closed:
            return
        self._closed = True
        fd, self._fd = self._fd, -1
        try:
            if fd >= 0 and self.published:
                os.fsync(fd)
        finally:
            if fd >= 0:
                os.close(fd)
            if not self.published and self.temp_path is not None:
                try:
                    os.unlink(self.temp_path)
                except FileNotFoundError:
                    pass
            if self.original is not None:
                self.original.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "OutputFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _sync_directory(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # pragma: no cover - e.g. not permitted on this platform
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some file systems refuse fsync on directories
        pass
    finally:
        os.close(fd)
