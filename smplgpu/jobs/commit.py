"""The one path by which any job (cache, fit, synth, demo) makes a finished output
its own, and the rules it rests on:

- ours: what is at an output path may be replaced only if the manifest records it as
  a project output (`is_ours`);
- not ours: it is kept if it already holds exactly what was computed (a record lost to
  a damaged manifest) and recorded, else the input fails and nothing there is touched;
- ours or nothing there: recorded as being written (so a rerun knows the path holds a
  project output), moved into place, recorded as done with the input's identity as it
  was when read (`input_identity`) and the output's own (`output_identity`)."""
from __future__ import annotations

import hashlib
import os

from ..core.atomic import atomic_write, fsync_dir, holds_bytes, remove_path, temporary_path
from ..formats.writers import output_hash, output_size


def is_ours(entry) -> bool:
    """Whether the manifest's record `entry` of an output path makes what is there a
    project output."""
    return entry is not None


def input_identity(path: str) -> dict:
    """An input's identity for its done record, taken when it is read."""
    st = os.stat(path)
    return {"input": path, "input_size": st.st_size, "input_mtime_ns": st.st_mtime_ns}


def output_identity(path: str) -> dict:
    """The very file (or per-frame folder) a done record is about."""
    st = os.lstat(path)
    return {"output_inode": st.st_ino, "output_mtime_ns": st.st_mtime_ns}


def commit(ledger, rel: str, out: str, place, holds_same, done, mark_writing: bool = True) -> dict:
    """Make `out` (output `rel` of the ledger's folder) this unit's output: place() moves
    the computed output there, holds_same() tells whether `out` already holds it, done()
    gives the done record's fields once it is in place. `mark_writing`: record the
    path as being written first (off for synth shards: one settings record covers the
    folder, so an unrecorded shard is recomputed identical and kept). Returns the done
    record; ValueError if `out` is not ours and holds something else."""
    if os.path.lexists(out) and not ledger.may_replace(rel):
        if not holds_same():
            raise ValueError(f"{out} exists and was not written by smplgpu {ledger.job}: it is not "
                             "replaced (choose another -o or move it away)")
    else:
        if mark_writing:
            ledger.record(rel, output=rel, state="writing", job_id=ledger.job_id)
        place()
    record = {"output": rel, "state": "done", **done(), **output_identity(out)}
    ledger.record(rel, **record)
    return record


def commit_bytes(ledger, rel: str, out: str, data: bytes, mark_writing: bool = True, **done) -> dict:
    """commit() of an output held in memory (a fit, a picture, a topology file)."""
    return commit(ledger, rel, out, lambda: atomic_write(out, lambda f: f.write(data), ledger.job_id),
                  lambda: holds_bytes(out, data),
                  lambda: {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data), **done}, mark_writing)


def commit_temporary(ledger, rel: str, out: str, tmp: str, digest: str, **done) -> dict:
    """commit() of an output streamed into its temporary `tmp` (SHA-256 `digest`): the
    temporary is renamed into place, or removed when what is there is kept."""
    def holds_same():
        same = _same_output(out, tmp, digest)
        remove_path(tmp)
        return same

    return commit(ledger, rel, out, lambda: _replace(tmp, out, temporary_path(out + ".old", ledger.job_id)),
                  holds_same, lambda: {"sha256": digest, "size": output_size(out), **done})


def _same_output(out, tmp, digest) -> bool:
    """Whether an unrecorded output already holds exactly what was computed."""
    try:
        return (os.path.isdir(out) == os.path.isdir(tmp) and not os.path.islink(out)
                and output_size(out) == output_size(tmp) and output_hash(out) == digest)
    except OSError:
        return False


def _replace(tmp, out, aside):
    """Rename `tmp` onto `out`; an earlier output folder there is moved aside first (a
    folder cannot be renamed over) and removed after."""
    if os.path.isdir(out) and not os.path.islink(out):
        os.rename(out, aside)
        os.rename(tmp, out)
        remove_path(aside)
    else:
        os.replace(tmp, out)
    fsync_dir(os.path.dirname(out))
