"""Atomic file and directory writes, replacement by rename-aside, and ownership of what dynarend writes.

The promises (README "Reliability"):

- **A reader never sees a half-written output.** Everything is written under a temporary sibling name and renamed
  into place when complete.
- **An old output stays whole until its replacement is complete.** The new folder is written complete under
  ``.<name>.<host>.<pid>.<rand>.partial``, then exchanged with ``<name>`` in one atomic step (Linux
  ``renameat2(RENAME_EXCHANGE)``), so ``<name>`` is at every instant the old or the new output, whole; the old one
  is then removed. On a file system without the exchange, *rename-aside*: the old one is renamed to
  ``.<name>.<host>.<pid>.<rand>.old``, the new one to ``<name>``, the old one removed; a kill between the two renames
  leaves the old output whole under its ``.old`` name, and the next write to the same path (:func:`recover`) renames
  it back; an ``.old`` beside a present ``<name>`` is removed (the swap had finished).
- **Temporaries carry the writer's host and pid** and are collected by the next writer of the same path once that
  process is gone; a live writer's temporaries are left alone.
- **dynarend replaces or deletes only folders it wrote.** Every folder written through :func:`atomic_output` carries
  the marker file :data:`OWNER_MARKER`; a folder without it (and without a dynarend manifest, as written by versions
  before the marker) is never replaced or removed: :class:`~dynarend_data.errors.OwnershipError` names it.
- **Outputs get the user's umask** (``mkstemp``/``mkdtemp`` create 0600/0700 entries, which would survive the rename).

- **One writer per output**: :func:`writer_lock` (an advisory ``flock`` on ``.<name>.lock`` beside the dataset,
  records folder or export) makes a second writer fail at once, naming the holder; the kernel drops the lock when
  the holder exits or is killed.

Testing hooks: ``DYNAREND_FAILPOINT=<name>`` SIGKILLs the process at the named point of a replacement
(:data:`FAILPOINTS`), so that tests can kill a real command inside the swap window; ``DYNAREND_LOCK_HOLD_S=<s>``
makes a writer wait that long after taking its lock, so that tests can start a second writer while it holds it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import os
import re
import secrets
import shutil
import signal
import socket
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from dynarend_data.errors import DynarendError, OwnershipError

#: The file inside every folder that dynarend wrote (JSON: what wrote it).
OWNER_MARKER = ".dynarend-output.json"

#: Top-level manifests that mark a folder written by a dynarend version from before :data:`OWNER_MARKER`.
_LEGACY_MANIFESTS = ("dataset.json", "index.json", "report.json", "episode.json")

#: The points of a replacement at which ``DYNAREND_FAILPOINT`` kills the process.
FAILPOINTS = ("io.before-aside", "io.after-aside", "io.after-swap")

_HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:32] or "host"


def _failpoint(name: str) -> None:
    if os.environ.get("DYNAREND_FAILPOINT") == name:
        os.kill(os.getpid(), signal.SIGKILL)


def umask() -> int:
    """The process's umask (read without changing it where /proc allows)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    old = os.umask(0o022)  # pragma: no cover - no /proc: set and restore
    os.umask(old)  # pragma: no cover
    return old  # pragma: no cover


def _tag() -> str:
    return f"{_HOST}.{os.getpid()}.{secrets.token_hex(4)}"


def _temp_re(name: str) -> re.Pattern[str]:
    host, pid, rand = r"(?P<host>[A-Za-z0-9-]+)", r"(?P<pid>\d+)", r"[0-9a-f]+(?:\.[A-Za-z0-9_]+)?"
    return re.compile(rf"^\.{re.escape(name)}\.{host}\.{pid}\.{rand}\.(?P<kind>partial|old|tmp)$")


def temp_name(name: str, kind: str = "tmp") -> str:
    """A temporary name for ``name`` in its folder: ``.<name>.<host>.<pid>.<rand>.<kind>`` (see :func:`recover`)."""
    return f".{name}.{_tag()}.{kind}"


_ANY_TEMP_RE = re.compile(r"\.(?P<host>[A-Za-z0-9-]+)\.(?P<pid>\d+)\.[0-9a-f]+(?:\.[A-Za-z0-9_]+)?"
                          r"\.(?:partial|old|tmp)$")


def is_stale_temporary(filename: str) -> bool:
    """Whether ``filename`` is a temporary (:func:`temp_name`) of a writer on this host whose process is gone."""
    m = _ANY_TEMP_RE.search(filename)
    return m is not None and m["host"] == _HOST and not _pid_alive(int(m["pid"]))


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


def recover(path: Path) -> list[Path]:
    """Finish or undo an interrupted replacement of ``path`` and collect temporaries of writers that are gone.

    Returns:
        The temporaries removed or renamed.
    """
    path = Path(path)
    parent = path.parent
    if not parent.is_dir():
        return []
    pattern = _temp_re(path.name)
    touched: list[Path] = []
    with contextlib.suppress(OSError):
        for p in sorted(parent.iterdir()):
            m = pattern.match(p.name)
            if m is None:
                continue
            mine = m["host"] == _HOST
            if mine and _pid_alive(int(m["pid"])):
                continue
            if not mine:  # another machine's writer (shared disk): its pid means nothing here
                continue
            if m["kind"] == "old":
                if path.exists() or path.is_symlink():
                    _remove(p)  # the swap had finished: the old output goes
                else:
                    os.rename(p, path)  # the swap was cut between its renames: the old output comes back
            else:
                _remove(p)
            touched.append(p)
    if _collect_lock(path):
        touched.append(lock_path(path))
    return touched


def _collect_lock(target: Path) -> bool:
    """Remove the lock file of ``target`` left by a killed holder (nobody holds it); False when held or absent."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return False
    path = lock_path(target)
    if str(path) in _HELD or not path.is_file():
        return False
    try:
        fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        st, now = os.fstat(fd), os.stat(path)
        if (st.st_dev, st.st_ino) != (now.st_dev, now.st_ino):
            return False
        os.unlink(path)
        return True
    except OSError:  # held (BlockingIOError), or gone meanwhile
        return False
    finally:
        os.close(fd)


def _chmod_umask(p: Path, full: int) -> None:
    with contextlib.suppress(OSError):
        os.chmod(p, full & ~umask())


def apply_umask(path: Path) -> None:
    """Give a file written through ``mkstemp`` or a library (mode 0600) the user's umask, as ``open`` would."""
    _chmod_umask(Path(path), 0o666)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same directory, fsync, rename), umask modes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{_tag()}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def mark_owned(folder: Path, what: str = "") -> None:
    """Write :data:`OWNER_MARKER` into ``folder`` (which dynarend wrote)."""
    from dynarend_data import __version__

    doc = {"written_by": "dynarend-data", "version": __version__, "what": what or Path(folder).name}
    (Path(folder) / OWNER_MARKER).write_text(json.dumps(doc) + "\n", encoding="utf-8")
    _chmod_umask(Path(folder) / OWNER_MARKER, 0o666)


def is_owned(folder: Path) -> bool:
    """Whether dynarend wrote ``folder``: its marker, or (older versions) a dynarend manifest at its top."""
    folder = Path(folder)
    if folder.is_symlink() or not folder.is_dir():
        return False
    if (folder / OWNER_MARKER).is_file():
        return True
    for name in _LEGACY_MANIFESTS:
        with contextlib.suppress(OSError, ValueError, UnicodeDecodeError):
            p = folder / name
            if p.is_file() and p.stat().st_size < 64 << 20:
                doc = json.loads(p.read_text(encoding="utf-8"))
                if isinstance(doc, dict) and str(doc.get("format", "")).startswith("dynarend."):
                    return True
    return False


def check_replaceable(path: Path) -> None:
    """Raise :class:`OwnershipError` unless ``path`` is absent, a file, or a folder dynarend wrote."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink() and not is_owned(path):
        try:
            shown = sorted(p.name for p in path.iterdir())[:5]
        except OSError:
            shown = ["(unreadable)"]
        if not shown:
            return  # an empty folder: nothing to lose
        raise OwnershipError(
            f"{path}: this folder was not written by dynarend (no {OWNER_MARKER} and no dynarend manifest; it holds "
            f"{', '.join(shown)}); dynarend will not replace or delete it: choose another output folder or remove "
            f"it yourself"
        )


def remove_owned(path: Path) -> bool:
    """Remove the folder ``path`` if dynarend wrote it (by rename first, so a kill leaves nothing half-deleted).

    Returns:
        Whether it was removed; a folder that dynarend did not write raises :class:`OwnershipError`.
    """
    path = Path(path)
    if not path.exists():
        return False
    check_replaceable(path)
    aside = path.with_name(f".{path.name}.{_tag()}.old")
    os.rename(path, aside)
    _remove(aside)
    return True


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    if os.environ.get("DYNAREND_NO_RENAME_EXCHANGE") or not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):  # pragma: no cover - glibc < 2.28
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EXDEV):  # a file system without it
        return False
    raise OSError(err, os.strerror(err), str(b))


def _replace(tmp_target: Path, path: Path) -> None:
    """Move the complete ``tmp_target`` to ``path``, swapping out an existing folder.

    In one atomic exchange where the file system has it, else renamed aside first (then :func:`recover` finishes or
    undoes a swap cut between its two renames).
    """
    _failpoint("io.before-aside")
    if (path.exists() or path.is_symlink()) and path.is_dir() and not path.is_symlink():
        if _exchange(tmp_target, path):  # ``path`` is the new folder; ``tmp_target`` holds the old one
            _failpoint("io.after-aside")
            _failpoint("io.after-swap")
            _remove(tmp_target)
            return
        aside = path.with_name(f".{path.name}.{_tag()}.old")
        os.rename(path, aside)
        _failpoint("io.after-aside")
        os.rename(tmp_target, path)
        _failpoint("io.after-swap")
        _remove(aside)
    else:
        os.replace(tmp_target, path)


@contextlib.contextmanager
def atomic_output(path: Path, *, overwrite: bool = False, is_dir: bool = False, owned: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write to; on success move it to ``path`` (rename-aside), on failure remove it.

    Args:
        path: the final file or directory.
        overwrite: replace an existing ``path``; without it an existing path raises ``FileExistsError``. A folder
            is replaced only when dynarend wrote it (:func:`is_owned`), else :class:`OwnershipError`.
        is_dir: create the temporary path as an empty directory (otherwise only its parent exists).
        owned: write :data:`OWNER_MARKER` into the new folder (``is_dir`` only).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists (pass overwrite to replace it)")
    check_replaceable(path)
    tmp = path.with_name(f".{path.name}.{_tag()}.partial")
    os.mkdir(tmp)  # mode 0777 less the umask (mkdtemp's 0700 would survive the rename)
    target = tmp if is_dir else tmp / path.name
    try:
        yield target
        if is_dir and owned and target.is_dir():
            mark_owned(target)
        check_replaceable(path)  # it may have appeared while we wrote
        _replace(target, path)
    finally:
        if tmp.exists():
            _remove_partial(tmp)


def _remove_partial(tmp: Path) -> None:
    """Remove a failed write's temporary folder, waiting briefly for writes still in flight.

    A library with its own I/O thread (zarr v3's event loop: ``asyncio.gather`` raises the first error while the
    other writes of the batch go on) can create a file after the exception reached us, even after one ``rmtree``
    emptied the folder (a late ``zarr.json`` recreates it). So the folder must stay gone for
    :data:`_PARTIAL_QUIET_S` before this returns, retried for up to :data:`_PARTIAL_LIMIT_S` (this failure path
    only).
    """
    import time

    deadline = time.monotonic() + _PARTIAL_LIMIT_S
    while True:
        shutil.rmtree(tmp, ignore_errors=True)
        if not tmp.exists():
            time.sleep(_PARTIAL_QUIET_S)
            if not tmp.exists():
                return
        if time.monotonic() > deadline:
            return
        time.sleep(0.05)


#: How long a failed write's temporary folder must stay removed, and how long removing it may be retried (seconds).
_PARTIAL_QUIET_S = 0.2
_PARTIAL_LIMIT_S = 3.0


# ---------------------------------------------------------------------------------------------------- locks


class LockError(DynarendError):
    """Another dynarend process is writing the same dataset, records folder or export (it holds the lock)."""


#: The lock files this process holds (real path -> depth), so that a stage called inside another's lock goes on.
_HELD: dict[str, int] = {}
_HELD_GUARD = threading.Lock()


def lock_path(target: Path) -> Path:
    """The lock file of the output ``target``: ``.<name>.lock`` beside it (its real path, so symlinks share it).

    Beside, not inside: ingest and ``--overwrite`` replace the whole folder (a lock inside would go with it), and an
    output that does not exist yet has no inside.
    """
    real = Path(os.path.realpath(target))
    return real.with_name(f".{real.name}.lock")


def _holder_text(path: Path) -> str:
    """Who holds ``path`` (from the JSON its holder wrote), for the error message."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8")[:4096])
        if not isinstance(doc, dict):
            raise ValueError
    except (OSError, ValueError, UnicodeDecodeError):
        return "a process that has not yet said who it is"
    return (f"pid {doc.get('pid', '?')} on {doc.get('host', '?')} (`{str(doc.get('command', '?'))[:200]}`, "
            f"since {doc.get('since', '?')})")


def _open_locked(path: Path, target: Path) -> int:
    """Open ``path`` (created), flock it exclusively without waiting, make sure it is still the file at ``path``.

    Returns:
        The locked descriptor; ``LockError`` naming the holder when another process holds it.
    """
    import fcntl

    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise LockError(f"{target}: another dynarend command is writing it: {_holder_text(path)} holds the lock "
                            f"{path}; wait for it to finish or stop it (the lock goes when it ends)") from None
        except BaseException:
            os.close(fd)
            raise
        try:  # the previous holder removes the file on release: ours must be the one at ``path`` now
            st, now = os.fstat(fd), os.stat(path)
            if (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino):
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)


@contextlib.contextmanager
def writer_lock(target: Path, command: str, *, create_parent: bool = True) -> Iterator[Path | None]:
    """Hold the advisory lock of the output ``target`` (a dataset, a records folder, an export) while writing it.

    One writer per target: a second one fails at once with :class:`LockError` naming the holder (pid, host,
    command, since when) and the lock file. The lock is ``fcntl.flock`` on :func:`lock_path` (``.<name>.lock``
    beside the target, holding the holder's JSON); the kernel releases it when the holder exits or is killed, so a
    killed writer never blocks the next one. The file is removed on release. Where the folder beside cannot be
    written (a read-only parent), the lock is ``<target>/.dynarend.lock`` inside an existing target. Re-entrant
    within one process (a stage that calls another on the same target goes on); not POSIX: no lock.

    Args:
        target: the output path.
        command: what is writing (``"dynarend ingest"``), shown to a second writer.
        create_parent: create the target's parent to hold the lock file; otherwise a missing parent means no
            lock (the command fails on its missing input itself).

    Yields:
        The lock file, or None where no lock is taken.
    """
    try:
        import fcntl  # noqa: F401
    except ImportError:  # pragma: no cover - not POSIX
        yield None
        return
    path = lock_path(target)
    if not path.parent.is_dir():
        if not create_parent:
            yield None
            return
        path.parent.mkdir(parents=True, exist_ok=True)
    key = str(path)
    with _HELD_GUARD:
        if key in _HELD:
            _HELD[key] += 1
            held = True
        else:
            held = False
    if held:
        try:
            yield path
        finally:
            with _HELD_GUARD:
                _HELD[key] -= 1
        return
    denied = (errno.EACCES, errno.EPERM, errno.EROFS)
    try:
        fd = _open_locked(path, target)
    except OSError as err:
        inside = Path(os.path.realpath(target))
        if err.errno not in denied or not inside.is_dir():
            raise LockError(f"{path}: cannot create the lock file: {os.strerror(err.errno or errno.EIO)}") from None
        path = inside / ".dynarend.lock"  # a read-only parent: the lock inside the existing target
        key = str(path)
        try:
            fd = _open_locked(path, target)
        except OSError as err2:
            raise LockError(f"{path}: cannot create the lock file: {os.strerror(err2.errno or errno.EIO)}") from None
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    doc = {"pid": os.getpid(), "host": socket.gethostname(), "command": command, "since": now,
           "argv": " ".join(sys.argv)[:500]}
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(doc) + "\n").encode("utf-8"), 0)
    with _HELD_GUARD:
        _HELD[key] = 1
    try:
        hold = os.environ.get("DYNAREND_LOCK_HOLD_S")  # testing hook: keep the lock a while before writing
        if hold:
            import time

            time.sleep(float(hold))
        yield path
    finally:
        with _HELD_GUARD:
            _HELD.pop(key, None)
        with contextlib.suppress(OSError):
            os.unlink(path)  # still ours (locked): a process that opened it before retries on the new file
        os.close(fd)  # releases the flock


_F = TypeVar("_F", bound=Callable[..., Any])


def check_apart(out: Path, source: Path, *, inside_ok: bool | None = None) -> None:
    """Raise :class:`OwnershipError` when writing ``out`` would replace or write into the input ``source``.

    ``out`` equal to ``source``, or holding it, would delete the input when the output replaces it. ``out`` inside
    ``source`` is refused when ``inside_ok`` is False and allowed when True (a folder of recordings may hold the
    dataset made from them). By default it is refused when it lands on one of the input's own entries
    (``export --to ply --out DATASET/episodes`` replaced the episodes; ``--out DATASET/dataset.json``), and allowed in
    a new subfolder or in a dynarend output kept inside (``DATASET/records``, which ``validate`` looks for). Symlinks
    are resolved.
    """
    o, s = Path(out).resolve(), Path(source).resolve()
    if o == s or s.is_relative_to(o):
        raise OwnershipError(f"{out}: the output {'is' if o == s else 'holds'} the input {source}; writing it would "
                             f"replace the input: choose an --out outside it")
    if not o.is_relative_to(s) or inside_ok:
        return
    entry = s / o.relative_to(s).parts[0]
    own_output = is_owned(entry)  # a dynarend output kept inside (records/: index.json), not the input's own part
    if inside_ok is False or ((entry.exists() or entry.is_symlink()) and not own_output):
        raise OwnershipError(f"{out}: the output is inside the input {source} (on its {entry.name}); writing it would "
                             f"change the input: choose an --out outside it")


def locked_output(param: str, command: str, *, create_parent: bool = True,
                  inputs: tuple[str, ...] = ()) -> Callable[[_F], _F]:
    """Decorate a stage function so that it runs inside :func:`writer_lock` of its argument ``param``.

    Args:
        param: the name of the argument that is the output path (``"out"``, ``"dataset"``).
        command: what is writing, for the holder's record (``"dynarend keyframe"``).
        create_parent: as :func:`writer_lock`.
        inputs: the names of the arguments that are input paths (a path or a sequence of paths): the output may
            not be, hold, or lie inside one of them (:func:`check_apart`), checked before the lock is taken.
    """
    import functools
    import inspect

    def wrap(fn: _F) -> _F:
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def inner(*args: Any, **kwargs: Any) -> Any:
            bound = sig.bind(*args, **kwargs).arguments
            target = bound.get(param)
            if target is None:
                return fn(*args, **kwargs)
            for name in inputs:
                value = bound.get(name)
                for source in ([value] if isinstance(value, (str, os.PathLike)) else value or []):
                    check_apart(Path(target), Path(source))
            with writer_lock(Path(target), command, create_parent=create_parent):
                return fn(*args, **kwargs)

        return inner  # type: ignore[return-value]

    return wrap
