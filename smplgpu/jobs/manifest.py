"""The job manifest: OUTDIR/manifest.jsonl, one JSON record per line, appended by every
job that shares the folder. A unit (sequence, shard) is recorded twice: "writing" before
its output is renamed into place (so a rerun knows the file at that path is a project
output it may replace) and "done" with its size, frames and SHA-256 after. A damaged
line (torn by a kill, garbage, not UTF-8, absurdly nested) is skipped with a warning and
its unit is redone; a file of that name with lines but not one record is a user's own,
and is refused rather than appended to."""
from __future__ import annotations

import fcntl
import json
import logging
import os

log = logging.getLogger("smplgpu")

LAYOUT = 2  # of outputs and records; folders written by another layout are refused
NAME = "manifest.jsonl"
SYNTH_FORMAT_1_NAME = "manifest.json"  # the one file of synth datasets of format 1
NAMES = (NAME, SYNTH_FORMAT_1_NAME)  # no output takes these names
# the `kind` of records of files that the units of one folder share (the topology
# beside point-only caches), not outputs of one unit
SHARED_FILE_KIND = "topology"
KIND_UNIT = ".smplgpu-job"  # a new manifest's first record, naming the job; no output takes the name


def has_manifest(outdir: str) -> bool:
    """Whether a job has recorded anything in `outdir`."""
    return os.path.isfile(os.path.join(outdir, NAME))


class Manifest:
    """Records by unit name, last one wins; `refresh` reads what other jobs appended."""

    def __init__(self, outdir: str, job: str, name: str = NAME, readonly: bool = False):
        self.path, self.job = os.path.join(outdir, name), job
        if os.path.islink(self.path):  # appends would land wherever it points
            raise ValueError(f"{self.path} is a link; the manifest must be a file of the folder (move it away)")
        if os.path.isdir(self.path):
            raise ValueError(f"{self.path} is a folder; the manifest must be a file (move it away)")
        self.entries: dict = {}
        self.damaged = 0  # lines skipped: records lost, so outputs may exist without one
        self._offset = 0
        try:
            flags = (os.O_RDONLY if readonly else os.O_RDWR | os.O_APPEND | os.O_CREAT) | os.O_NOFOLLOW
            self._fd = os.open(self.path, flags, 0o666)
        except OSError as e:
            raise ValueError(f"{self.path}: cannot open the manifest ({e.strerror})") from None
        self.refresh()
        if self.damaged and not self.entries and not readonly:  # a user's own file of that name
            self.close()
            raise self._not_a_manifest()
        if not readonly and not self.entries:
            self._claim_kind()

    def _claim_kind(self) -> None:
        """Record which job the folder is for, under the manifest's lock: of two jobs of
        other kinds started at once on a new folder, the second refuses it here, before
        it writes anything (each saw an empty manifest)."""
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            self.refresh()  # raises if a job of another kind got here first
            if not self.entries:
                # under the lock no job is midway through a line: text after the last
                # newline is a user's (a one-line file, as json.dump writes it)
                if self.damaged or self._unended_text():
                    raise self._not_a_manifest()
                self._write_locked(KIND_UNIT, {"state": "kind"})
        except BaseException:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            self.close()
            raise
        fcntl.flock(self._fd, fcntl.LOCK_UN)

    def _not_a_manifest(self) -> ValueError:
        return ValueError(f"{self.path} holds no smplgpu record: it is not a job's manifest and is "
                          "not appended to (choose another -o or move it away)")

    def _unended_text(self) -> bool:
        """Whether bytes other than whitespace follow the last line `refresh` read."""
        offset, size = self._offset, os.fstat(self._fd).st_size
        while offset < size:
            chunk = os.pread(self._fd, min(size - offset, 1 << 20), offset)
            if not chunk or chunk.strip():
                return bool(chunk)
            offset += len(chunk)
        return False

    def refresh(self) -> None:
        size = os.fstat(self._fd).st_size
        if size <= self._offset:
            return
        data = os.pread(self._fd, size - self._offset, self._offset)
        end = data.rfind(b"\n") + 1  # a last line without its newline may still be being written
        for number, line in enumerate(data[:end].splitlines()):
            self._parse(line, number)
        self._offset += end

    def _parse(self, line: bytes, number: int) -> None:
        if not line.strip():
            return
        try:
            record = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as e:
            self.damaged += 1
            log.warning("%s: skipped a damaged line (%s); its unit will be redone",
                        self.path, type(e).__name__)
            return
        if not isinstance(record, dict) or not isinstance(record.get("unit"), str):
            if isinstance(record, dict) and "output" in record and "layout" not in record:
                raise ValueError(f"{self.path} was written by an older smplgpu (output layout 1); "
                                 f"this version writes layout {LAYOUT}: choose a new -o or move "
                                 "the old outputs away")
            self.damaged += 1
            log.warning("%s: skipped a line that is not a record; its unit will be redone", self.path)
            return
        if record.get("layout") != LAYOUT:
            raise ValueError(f"{self.path} holds records of output layout {record.get('layout')}; "
                             f"this version writes layout {LAYOUT}: choose a new -o")
        if record.get("job") != self.job:
            raise ValueError(f"{os.path.dirname(self.path)} holds the output of `smplgpu {record.get('job')}`, "
                             f"not of `smplgpu {self.job}`: choose another -o")
        self.entries[record["unit"]] = record

    def get(self, unit: str):
        return self.entries.get(unit)

    def append(self, unit: str, **record) -> dict:
        """Append one record, durably; a line torn by a killed job is ended first so
        this one is not glued onto it."""
        fcntl.flock(self._fd, fcntl.LOCK_EX)  # appends of jobs sharing the folder never interleave
        try:
            return self._write_locked(unit, record)
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    def append_once(self, unit: str, **record) -> dict:
        """The record of `unit`: the one a job sharing the folder appended first, or this
        one, appended now (the look and the append under one lock, so two jobs started
        at once cannot both append theirs)."""
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            self.refresh()
            return self.entries.get(unit) or self._write_locked(unit, record)
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    def _write_locked(self, unit: str, record: dict) -> dict:
        record = {"layout": LAYOUT, "job": self.job, "unit": unit, **record}
        line = (json.dumps(record, sort_keys=True, default=_plain) + "\n").encode()
        size = os.fstat(self._fd).st_size
        if size and os.pread(self._fd, 1, size - 1) != b"\n":
            line = b"\n" + line
        os.write(self._fd, line)
        os.fsync(self._fd)
        self.entries[unit] = record
        return record

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _plain(value):
    """JSON for NumPy scalars and tuples in records."""
    if hasattr(value, "item"):
        return value.item()
    return list(value)
