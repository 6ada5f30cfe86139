"""The one path by which any job (cache, fit, synth, demo) makes a finished output
its own, and the rules it rests on:

- ours: what is at an output path may be replaced only if it is the very file (or
  per-frame folder) the manifest records (`is_ours`): a regular file of the recorded
  inode, size and mtime_ns, or a real folder of the recorded inode holding exactly the
  recorded frame files. A link, a folder where a file was, a file where a folder was,
  anything else in a per-frame folder, or a record without that identity (made before
  it was recorded) is not ours;
- not ours: it is kept if it already holds exactly what was computed (a record lost to
  a damaged manifest) and recorded, else the input fails and nothing there (or behind
  a link there) is touched;
- ours or nothing there: recorded as being written (so a rerun knows what it replaces),
  moved into place, recorded as done with the input's identity as it was when read
  (`input_identity`) and the output's own (`output_identity`). An input that changed
  since it was read is not recorded (`InputChanged`): its unit is redone."""
from __future__ import annotations

import hashlib
import os
import stat

from ..core.atomic import atomic_write, fsync_dir, holds_bytes, remove_path, temporary_path
from ..formats.writers import output_hash, output_size

# the fields of a record that say which file (or folder) it is about
_IDENTITY = ("output_inode", "output_mtime_ns", "size", "files")


class InputChanged(Exception):
    """The input of a unit changed between its read and its commit."""

    def __init__(self, path: str):
        super().__init__(f"{path}: changed while it was read")
        self.path = path


def is_ours(entry, path: str) -> bool:
    """Whether the manifest's record `entry` of an output makes what is at `path` a
    project output: the very file or folder the record (or, for a record of a unit
    being written, the record it replaces) describes."""
    if not entry:
        return False
    return _is_the_output(entry, path) or _is_the_output(entry.get("was") or {}, path)


def _is_the_output(identity: dict, path: str) -> bool:
    if "output_inode" not in identity:
        return False
    try:
        st = os.lstat(path)
    except OSError:
        return False
    if st.st_ino != identity["output_inode"]:
        return False
    if stat.S_ISREG(st.st_mode):
        return "files" not in identity and (st.st_size, st.st_mtime_ns) == (identity.get("size"),
                                                                             identity.get("output_mtime_ns"))
    if stat.S_ISDIR(st.st_mode) and "files" in identity:
        # each frame file as recorded: a frame the user edited in place is the user's now
        return (_frame_files(path) == sorted(identity["files"])
                and identity.get("files_digest") in (None, frame_files_digest(path)))
    return False


def _frame_files(folder: str):
    """The names in `folder` if every one is a regular file (not a link), else None."""
    try:
        entries = list(os.scandir(folder))
        if not all(e.is_file(follow_symlinks=False) for e in entries):
            return None
    except OSError:
        return None
    return sorted(e.name for e in entries)


def input_identity(path: str, with_hash: bool = False) -> dict:
    """An input's identity for its done record, taken when it is read (with its SHA-256
    for `--verify`: an edit that keeps size and mtime is seen too)."""
    st = os.stat(path)
    identity = {"input": path, "input_size": st.st_size, "input_mtime_ns": st.st_mtime_ns,
                "input_inode": st.st_ino}
    if stat.S_ISDIR(st.st_mode):  # a frame rewritten in place changes neither the folder's size nor mtime
        identity["input_files"] = frame_files_digest(path)
    if with_hash:
        identity["input_sha256"] = output_hash(path)  # a file, or a folder of frames
    return identity


def frame_files_digest(folder: str) -> str:
    """SHA-256 of (name, size, mtime_ns) of each file in a folder input (OBJ/PLY frames):
    one string, so that it compares equal once read back from the manifest's JSON."""
    h = hashlib.sha256()
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        if entry.is_file():
            st = entry.stat()
            h.update(os.fsencode(f"{entry.name}\0{st.st_size}\0{st.st_mtime_ns}\n"))
    return h.hexdigest()


def input_changed(identity: dict) -> bool:
    """Whether the input `identity` (input_identity) describes is no longer as it was."""
    try:
        now = input_identity(identity["input"], "input_sha256" in identity)
    except OSError:
        return True
    return any(identity.get(k) != v for k, v in now.items())


def output_identity(path: str) -> dict:
    """The very file (or per-frame folder, with its frame files) a record is about."""
    st = os.lstat(path)
    if stat.S_ISDIR(st.st_mode):
        return {"output_inode": st.st_ino, "files": sorted(os.listdir(path)), "files_digest": frame_files_digest(path)}
    return {"output_inode": st.st_ino, "output_mtime_ns": st.st_mtime_ns, "size": st.st_size}


def writing_record(ledger, rel: str, out: str) -> dict:
    """The record of output `rel` (at `out`) as being written; it keeps the identity of
    the project output it replaces, so that one stays ours should the job die first."""
    record = {"output": rel, "state": "writing", "job_id": ledger.job_id}
    earlier = ledger.recorded(rel)
    if is_ours(earlier, out):
        was = earlier if _is_the_output(earlier, out) else earlier["was"]
        record["was"] = {k: was[k] for k in _IDENTITY if k in was}
    return record


def not_ours_reason(out: str, job: str) -> str:
    """Why what is at `out` is not replaced, said for what it is."""
    if os.path.islink(out):
        what = "a link"
    elif os.path.isdir(out):
        what = "a folder, or files in it,"
    else:
        what = "a file"
    return (f"{out} exists and was not written by smplgpu {job} ({what} that is not the output the "
            "manifest records): it is not replaced or removed (choose another -o or move it away)")


def commit(ledger, rel: str, out: str, place, holds_same, done, mark_writing: bool = True,
           source: dict | None = None) -> dict:
    """Make `out` (output `rel` of the ledger's folder) this unit's output: place() moves
    the computed output there, holds_same() tells whether `out` already holds it, done()
    gives the done record's fields once it is in place. `mark_writing`: record the
    path as being written first (off for synth shards: one settings record covers the
    folder, so an unrecorded shard is recomputed identical and kept). `source`: the
    input's identity as read (input_identity), recorded; InputChanged if the input is
    no longer so. Returns the done record; ValueError if `out` is not ours and holds
    something else."""
    if source is not None and input_changed(source):
        raise InputChanged(source["input"])
    if os.path.lexists(out) and not ledger.may_replace(rel, out):
        if not holds_same():
            raise ValueError(not_ours_reason(out, ledger.job))
    else:
        if mark_writing:
            ledger.record(rel, **writing_record(ledger, rel, out))
        place()
    record = {"output": rel, "state": "done", **(source or {}), **done(), **output_identity(out)}
    ledger.record(rel, **record)
    return record


def commit_bytes(ledger, rel: str, out: str, data: bytes, mark_writing: bool = True,
                 source: dict | None = None, **done) -> dict:
    """commit() of an output held in memory (a fit, a picture, a topology file)."""
    return commit(ledger, rel, out, lambda: atomic_write(out, lambda f: f.write(data), ledger.job_id),
                  lambda: holds_bytes(out, data),
                  lambda: {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data), **done}, mark_writing,
                  source)


def commit_temporary(ledger, rel: str, out: str, tmp: str, digest: str, source: dict | None = None,
                     **done) -> dict:
    """commit() of an output streamed into its temporary `tmp` (SHA-256 `digest`): the
    temporary is renamed into place, and removed whenever it is not (kept output, an
    output not ours, a changed input)."""
    try:
        return commit(ledger, rel, out, lambda: _replace(tmp, out, temporary_path(out + ".old", ledger.job_id)),
                      lambda: _same_output(out, tmp, digest),
                      lambda: {"sha256": digest, "size": output_size(out), **done}, source=source)
    finally:
        remove_path(tmp)  # gone once renamed into place


def _same_output(out, tmp, digest) -> bool:
    """Whether an unrecorded output already holds exactly what was computed: the same
    kind of entry (never a link), the same frame files, size and hash."""
    try:
        if os.path.islink(out) or os.path.isdir(out) != os.path.isdir(tmp):
            return False
        if os.path.isdir(out) and _frame_files(out) != _frame_files(tmp):
            return False
        return output_size(out) == output_size(tmp) and output_hash(out) == digest
    except OSError:
        return False


def _replace(tmp, out, aside):
    """Rename `tmp` onto `out`; an earlier output folder there (ours: only its recorded
    frame files) is moved aside first (a folder cannot be renamed over) and its files
    removed after, one by one, so that nothing else could go with them."""
    if os.path.isdir(out) and not os.path.islink(out):
        os.rename(out, aside)
        os.rename(tmp, out)
        for name in os.listdir(aside):
            os.unlink(os.path.join(aside, name))
        os.rmdir(aside)
    else:
        os.replace(tmp, out)
    fsync_dir(os.path.dirname(out))
