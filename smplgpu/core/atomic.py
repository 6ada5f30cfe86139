"""Files written whole or not at all: temporaries named by the writer's job id (that only
this project's jobs write), atomic durable writes, hashing, and how a full disk is told.
A leaf: nothing above it is needed for it."""
from __future__ import annotations

import errno
import hashlib
import os
import queue
import re
import secrets
import shutil
import threading

TMP_PREFIX = ".smplgpu-tmp-"
JOB_ID_PATTERN = r"j[0-9]+-[0-9a-f]{8}"
TEMPORARY_NAME = re.compile(rf"^{re.escape(TMP_PREFIX)}({JOB_ID_PATTERN})\.")
# the longest file name (bytes) of Linux and macOS file systems: longer output names fail
NAME_MAX = 255
_HASHED_NAME = 32  # hex digits of a shortened temporary's name
_UMASK_LOCK = threading.Lock()


def read_umask() -> int:
    """The process's umask, without changing it where the system can tell it (Linux:
    /proc/self/status): setting it, even for an instant, races with threads creating
    files. Elsewhere it is set and restored at once, under a lock."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    with _UMASK_LOCK:
        mask = os.umask(0o077)  # the safest value for the instant it holds
        os.umask(mask)
    return mask


_UMASK = read_umask()  # what a plain open() would apply, read once as before


def new_job_id() -> str:
    return f"j{os.getpid()}-{secrets.token_hex(4)}"


_process_ids: dict = {}


def process_job_id() -> str:
    """The identity of writes made outside a job (model files, pictures, benchmarks)."""
    return _process_ids.setdefault(os.getpid(), new_job_id())


def temporary_path(path: str, job_id: str | None = None) -> str:
    """Where `path` is written before it is complete: beside it (one rename away), under
    a name that carries the writer's job id and that no output of a job can take. A
    name too long for that (the prefix takes about 30 bytes of NAME_MAX) is shortened
    to a hash of it, keeping the prefix, the job id (the cleanup tells whose it is)
    and a short extension (a writer may choose its format by it)."""
    head, tail = os.path.split(path)
    name = f"{TMP_PREFIX}{job_id or process_job_id()}."
    if len(os.fsencode(name + tail)) > NAME_MAX:
        ext = os.path.splitext(tail)[1]
        tail = hashlib.sha256(os.fsencode(tail)).hexdigest()[:_HASHED_NAME] + (ext if len(ext) <= 16 else "")
    return os.path.join(head, name + tail)


def fsync_dir(path: str) -> None:
    """Make a rename or creation in folder `path` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str, write, job_id: str | None = None) -> None:
    """Call write(fileobj) on a temporary beside `path`, fsync it, rename it into place
    and fsync the folder (with the permissions a plain open() would give)."""
    # the folder as the kernel resolves it (abspath would drop `link/..` as text and write
    # beside the link instead of beside its target), the last component kept as given
    directory = os.path.realpath(os.path.dirname(path) or ".")
    path = os.path.join(directory, os.path.basename(path))
    os.makedirs(directory, exist_ok=True)
    # the process in the name too: a job's workers may write one shared file (a folder's
    # topology) at the same time, each through a temporary of its own
    tmp = temporary_path(os.path.join(directory, f"p{os.getpid()}.{os.path.basename(path)}"), job_id)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
        fsync_dir(directory)
    except BaseException:
        remove_path(tmp)
        raise


def remove_path(path: str) -> None:
    """Remove a file or a folder tree if it is there."""
    try:
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path)
        else:
            os.unlink(path)
    except FileNotFoundError:
        pass


# --- hashing ------------------------------------------------------------------------

def holds_bytes(path: str, data: bytes) -> bool:
    """Whether `path` is a regular file (not a link) holding exactly `data`: a file a job
    would write that is already there, kept rather than replaced (a record of it lost,
    or a user's copy of the very bytes)."""
    return (os.path.isfile(path) and not os.path.islink(path) and os.path.getsize(path) == len(data)
            and file_hash(path) == hashlib.sha256(data).hexdigest())


def file_hash(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class BackgroundHash:
    """SHA-256 fed on its own thread, in order: hashing a cache costs about as much as
    writing it, and both release the GIL, so the two overlap instead of adding up.
    Buffers handed to `update` must not change afterwards."""

    def __init__(self, depth=2):
        self._hash = hashlib.sha256()
        self._queue = queue.Queue(maxsize=depth)  # bounds the bytes waiting to be hashed
        self._thread = threading.Thread(target=self._run, name="hash", daemon=True)
        self._thread.start()

    def _run(self):
        while (data := self._queue.get()) is not None:
            self._hash.update(data)

    def update(self, data):
        self._queue.put(data)

    def hexdigest(self) -> str:
        self._queue.put(None)
        self._thread.join()
        return self._hash.hexdigest()


# --- write errors -------------------------------------------------------------------

DISK_FULL = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


def is_disk_full(error: BaseException) -> bool:
    return isinstance(error, OSError) and error.errno in DISK_FULL


def disk_full_kind(error: BaseException) -> str:
    """How a job names a disk-full error: EFBIG is a file-size limit (ulimit -f), not space."""
    return "file-size limit" if getattr(error, "errno", None) == errno.EFBIG else "disk full"
