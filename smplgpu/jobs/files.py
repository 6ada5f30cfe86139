"""What jobs (cache, synth, fit) do with files, in one place: a job's identity and its
locks (its temporaries and atomic writes are smplgpu.core.atomic's), resolved paths that
cannot leave the output folder, and input discovery that visits each real folder once.

Locks are `fcntl.flock` locks on files under OUTDIR/.smplgpu-locks/: a job holds its
own for its whole life (so its temporaries can be told from a dead job's) and one per
unit of work (sequence, shard) while it computes it. They hold on local Linux and macOS
file systems; on network file systems only where the server supports flock (NFSv4, and
Linux clients of NFSv3 with lockd); elsewhere run one job per output folder."""
from __future__ import annotations

import fcntl
import fnmatch
import hashlib
import os
import re
import unicodedata

from ..core.atomic import JOB_ID_PATTERN, TEMPORARY_NAME, new_job_id, remove_path, temporary_path
from ..formats.writers import topology_names
from .manifest import NAMES

RESERVED_PREFIX = ".smplgpu"  # of the lock folder, temporaries and the manifest's kind record
LOCK_DIR = RESERVED_PREFIX + "-locks"
_UNIT_HASH = 24  # hex digits of a unit lock's name: unit-<hash>.lock


def is_reserved_name(name: str) -> bool:
    """Output names a unit may not take: the manifest, locks, temporaries and the
    topology files of point-only formats."""
    return (name in NAMES or name.startswith(RESERVED_PREFIX)
            or any(fnmatch.fnmatchcase(name, pattern) for pattern in topology_names("*")))


# --- locks --------------------------------------------------------------------------

def _try_lock(path: str, wait: bool = False) -> int | None:
    """An fd holding an exclusive flock on `path` (created if missing), or None if another
    holder has it (with `wait`, waits for it instead). Checks after locking that the path
    still names the locked file, so a holder may unlink its lock file before releasing it."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # unlinked by its last holder between our open and flock: retry


def _unlock(path: str, fd: int) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    os.close(fd)


class JobLock:
    """A running job's hold on one output folder: its identity (lock file held while it
    lives) and the units of work it has claimed. Several jobs may share a folder: each
    unit is computed by the one job that claimed it."""

    def __init__(self, outdir: str):
        self.outdir = outdir
        self.id = new_job_id()
        self.lock_dir = os.path.join(outdir, LOCK_DIR)
        if os.path.islink(self.lock_dir) or (os.path.exists(self.lock_dir) and not os.path.isdir(self.lock_dir)):
            raise ValueError(f"{self.lock_dir} is a link or a file; it must be the job's own folder (remove it)")
        os.makedirs(self.lock_dir, exist_ok=True)
        self._path = os.path.join(self.lock_dir, f"job-{self.id}.lock")
        self._fd = _try_lock(self._path)
        if self._fd is None:  # a fresh random name: only a clash of ids gets here
            raise RuntimeError(f"{self._path}: job lock taken by another process")
        self._units: dict = {}  # unit -> (lock path, fd)

    def temporary(self, path: str) -> str:
        return temporary_path(path, self.id)

    def _unit_path(self, unit: str) -> str:
        # fsencode: a unit is named by a path, which may hold bytes that are not UTF-8
        digest = hashlib.sha256(os.fsencode(unit)).hexdigest()[:_UNIT_HASH]
        return os.path.join(self.lock_dir, f"unit-{digest}.lock")

    def claim(self, unit: str, wait: bool = False) -> bool:
        """Take `unit` for this job; False if another live job holds it (with `wait`,
        wait until that job lets it go)."""
        if unit in self._units:
            return True
        path = self._unit_path(unit)
        fd = _try_lock(path, wait)
        if fd is None:
            return False
        self._units[unit] = (path, fd)
        return True

    def release(self, unit: str) -> None:
        held = self._units.pop(unit, None)
        if held:
            _unlock(*held)

    def remove_dead_temporaries(self) -> int:
        """Remove temporaries under the folder whose job is gone, and never anything else.
        A job's lock file sits in the lock folder of its own output folder, which is this
        folder, a folder above it (a job on a parent folder) or one below it (a job on a
        sub-folder): the temporary's job is alive if a lock folder on the temporary's
        path up to the root holds its lock. Returns how many were removed."""
        removed, alive = 0, {self.id: True}

        def is_alive(job_id, folder):
            key = (job_id, folder)
            if job_id == self.id:
                return True
            if key not in alive:
                alive[key] = False
                for up in _ancestors(folder):
                    path = os.path.join(up, LOCK_DIR, f"job-{job_id}.lock")
                    if os.path.exists(path):
                        fd = _try_lock(path)
                        alive[key] = fd is None
                        if fd is not None:
                            _unlock(path, fd)
                        break
            return alive[key]

        for dirpath, dirnames, filenames in os.walk(self.outdir):
            if LOCK_DIR in dirnames:
                dirnames.remove(LOCK_DIR)
            for names, is_dir in ((list(dirnames), True), (filenames, False)):
                for name in names:
                    m = TEMPORARY_NAME.match(name)
                    if m and not is_alive(m.group(1), os.path.abspath(dirpath)):
                        remove_path(os.path.join(dirpath, name))
                        removed += 1
                        if is_dir:
                            dirnames.remove(name)
        for name in os.listdir(self.lock_dir):  # lock files of jobs killed before cleanup
            m = re.fullmatch(rf"job-({JOB_ID_PATTERN})\.lock", name)
            if m:
                is_alive(m.group(1), self.lock_dir)
            elif re.fullmatch(rf"unit-[0-9a-f]{{{_UNIT_HASH}}}\.lock", name):
                # a killed job's unit, if nobody holds it (a live claimer that loses the
                # race to this unlink retries, see _try_lock; this job's own claims hold)
                path = os.path.join(self.lock_dir, name)
                fd = _try_lock(path)
                if fd is not None:
                    _unlock(path, fd)
        return removed

    def close(self) -> None:
        for unit in list(self._units):
            self.release(unit)
        if self._fd is not None:
            _unlock(self._path, self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _ancestors(folder: str):
    """`folder` and every folder above it."""
    while True:
        yield folder
        parent = os.path.dirname(folder)
        if parent == folder:
            return
        folder = parent


# --- paths --------------------------------------------------------------------------

def name_key(name: str) -> str:
    """A name as case-insensitive file systems compare it: macOS APFS and Windows NTFS
    fold case (simply: lower(), not casefold(), which takes "ß" for "ss") and APFS also
    ignores Unicode normalisation (NFC "café" is NFD "café")."""
    return unicodedata.normalize("NFD", name).lower()


def is_inside(path: str, folder: str) -> bool:
    """True if real path `path` is `folder` or below it (both already resolved)."""
    return os.path.commonpath([path, folder]) == folder


def resolve_output(outdir_real: str, rel: str) -> str:
    """The path of output `rel` under the (resolved) output folder, its folder resolved
    but never its last component: a link at the output path is what is there (not
    ours, see jobs.commit), never a way to write behind it. ValueError if a link or
    `..` would take it outside."""
    given = os.path.join(outdir_real, rel)
    folder = os.path.realpath(os.path.dirname(given))
    path = os.path.join(folder, os.path.basename(given))
    if not is_inside(folder, outdir_real) or os.path.basename(given) in ("", ".", ".."):
        raise ValueError(f"its output {given} resolves to {os.path.realpath(given)}, "
                         f"outside the output folder {outdir_real}")
    return path


def prepare_output_folder(outdir: str) -> str:
    """Create the output folder (or check it is one); returns its real path. Errors name
    the folder and say what is wrong."""
    real = os.path.realpath(outdir)
    if os.path.exists(real) and not os.path.isdir(real):
        raise ValueError(f"-o {outdir!r} is a file, not a folder")
    try:
        os.makedirs(real, exist_ok=True)
    except OSError as e:
        raise ValueError(f"-o {outdir!r}: cannot create the folder ({e.strerror})") from None
    if not os.access(real, os.W_OK | os.X_OK):
        raise ValueError(f"-o {outdir!r}: the folder is not writable")
    return real


# --- discovery ----------------------------------------------------------------------

def _walk_files(root: str, max_depth: int | None = None):
    """(path as reached, real path) of every file under `root` (at most `max_depth`
    names deep), following links but visiting each real folder once (a `loop -> ..`
    link is not descended again)."""
    seen = set()
    stack = [(root, 1)]
    while stack:
        folder, depth = stack.pop()
        real = os.path.realpath(folder)
        if real in seen:
            continue
        seen.add(real)
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name, reverse=True)
        except OSError:
            continue
        for entry in entries:
            try:
                if entry.is_dir():
                    if max_depth is None or depth < max_depth:
                        stack.append((entry.path, depth + 1))
                elif entry.is_file():
                    yield entry.path, os.path.realpath(entry.path)
            except OSError:
                continue


def _glob_match(pattern: list, parts: list) -> bool:
    """Whether path segments `parts` match glob segments `pattern`: `**` spans any
    number of folders, other segments match one name (Python's glob semantics)."""
    if not pattern:
        return not parts
    if pattern[0] == "**":
        return any(_glob_match(pattern[1:], parts[i:]) for i in range(len(parts) + 1))
    return bool(parts) and fnmatch.fnmatchcase(parts[0], pattern[0]) and _glob_match(pattern[1:], parts[1:])


_MAGIC = re.compile(r"[*?[]")


def find_files(specs, accept):
    """(real path, real root) of each file named by `specs` (files, folders searched
    recursively, or globs) for which accept(name) is true, in sorted order, each real
    file once. Links are followed; each real folder is visited once. Outputs mirror
    the path of a file relative to its root."""
    found = {}
    for spec in specs:
        spec = os.fspath(spec)
        # a path that exists is that path, even with glob characters in its name (what the
        # shell hands on after expanding `in/*.npz` to `in/take[2].npz`)
        m = None if os.path.lexists(spec) else _MAGIC.search(spec)
        if m:
            static = spec[:m.start()]
            root = static if static.endswith(os.sep) else os.path.dirname(static)
            root = root or "."
            pattern = os.path.relpath(spec, root) if root != "." else spec
            if ".." in pattern.split(os.sep):
                raise ValueError(f"MOTION {spec!r}: '..' after a wildcard is not supported; "
                                 "write that part of the path without the wildcard")
            segments = pattern.split(os.sep)
            depth = None if "**" in segments else len(segments)
            hits = [(p, r) for p, r in _walk_files(root, depth)
                    if _glob_match(segments, os.path.relpath(p, root).split(os.sep))]
        elif os.path.isdir(spec):
            root, hits = spec, list(_walk_files(spec))
        elif os.path.isfile(spec):
            root, hits = os.path.dirname(spec) or ".", [(spec, os.path.realpath(spec))]
        else:
            raise ValueError(f"MOTION {spec!r}: no such file, folder or matching glob")
        real_root = os.path.realpath(root)
        for reached, real in hits:
            if accept(os.path.basename(reached)):
                # mirror the path as reached (a linked folder keeps its link's name)
                rel = os.path.relpath(os.path.abspath(reached), os.path.abspath(root))
                found.setdefault(real, (real_root, rel))
    return sorted((real, root, rel) for real, (root, rel) in found.items())


def free_bytes(path: str) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize
