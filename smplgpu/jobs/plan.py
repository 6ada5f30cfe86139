"""A job's plan, for any kind: the resolved output folder, the models, the job's lock,
the manifest, and the units still to do (each named by its output), with the one
resume check. Kinds that make one output per input file (cache, fit) have their inputs
checked here: an input under -o, two inputs of one output, an output outside -o or
taking a reserved name."""
from __future__ import annotations

import os
import stat
from dataclasses import dataclass

from ..core.atomic import NAME_MAX
from ..formats.motion import is_shape_only_name
from ..formats.writers import output_hash, output_size
from .commit import frame_files_digest, is_ours
from .errors import JobError
from .files import JobLock, is_inside, is_reserved_name, name_key, prepare_output_folder, resolve_output
from .library import ModelLibrary
from .manifest import Manifest, has_manifest


@dataclass
class Unit:
    """One unit of work (a sequence, a shard): its input (real path; None for a unit
    made from settings alone) and its output (relative to -o, and real)."""

    index: int
    path: str | None
    rel: str
    out: str


class Plan:
    """Checks `kind`'s models and inputs before anything is touched, then takes the
    folder (lock, manifest), removes dead jobs' temporaries and makes the units;
    `close` lets the folder go."""

    def __init__(self, kind):
        self.kind, self.s = kind, kind.settings
        self.library = ModelLibrary(self.s.model)  # models are checked before anything is touched
        found = kind.discover()
        self.outdir = prepare_output_folder(self.s.outdir)
        self.summary = kind.new_summary()
        inputs = self._inputs(found)  # refused before the job leaves anything in the folder
        self.lock = JobLock(self.outdir)
        try:
            self.manifest = Manifest(self.outdir, kind.name)
            self.lock.remove_dead_temporaries()
            self._make_units(found, inputs)
        except BaseException:
            self.lock.close()
            raise

    def close(self) -> None:
        self.manifest.close()
        self.lock.close()

    def _fail(self, path, reason):
        if self.s.strict:
            raise JobError(f"{path}: {reason}")
        self.summary.failures.append((path, reason))

    def _inputs(self, found) -> set:
        """The real paths of the inputs; files under -o that a job of this project wrote
        are outputs, not inputs, and any other input under -o refuses the job."""
        files = [(real, root, rel) for real, root, rel in found if real is not None]
        recorded = set()
        if has_manifest(self.outdir) and any(is_inside(r, self.outdir) for r, _, _ in files):
            earlier = Manifest(self.outdir, self.kind.name, readonly=True)
            earlier.close()
            recorded = {r.get("output") for r in earlier.entries.values()}
        inputs = set()
        for real, root, rel in files:
            if is_inside(real, self.outdir):
                rel_here = os.path.relpath(real, self.outdir)
                if rel_here in recorded or is_reserved_name(os.path.basename(real)) \
                        or rel_here.split(os.sep)[0].startswith(".smplgpu"):
                    continue  # an output of a job of this project, not an input
                raise JobError(f"-o {self.s.outdir!r} lies in the input tree and input {real} lies "
                               "under it; choose an output folder that holds no inputs")
            inputs.add(real)
        if self.kind.reads_inputs and not inputs \
                and not any(is_shape_only_name(os.path.basename(r)) for r, _, _ in files):
            raise JobError("no input files found in " + ", ".join(map(str, self.kind.specs)))
        return inputs

    def _make_units(self, found, inputs):
        self.units, claimed, folders = [], {}, set()
        # one file on a case-insensitive file system (macOS, Windows): output names are
        # compared as case-insensitive file systems compare them (name_key), with each
        # other and with what the manifest records
        folded = {name_key(r["output"]): (r["output"], "an earlier job") for r in self.manifest.entries.values()
                  if isinstance(r.get("output"), str) and os.path.lexists(os.path.join(self.outdir, r["output"]))}
        name_max = _name_max(self.outdir)
        for real, root, rel in found:
            if real is not None and real not in inputs:
                continue
            if real is not None and is_shape_only_name(os.path.basename(real)):
                self.summary.shape_only.append(real)
                continue
            rel_out = self.kind.output_name(rel)
            parents = set(_parents(rel_out))
            try:
                if rel_out.split(os.sep)[0] == "..":
                    raise ValueError(f"its output {rel_out} would lie outside the output folder")
                long = [p for p in rel_out.split(os.sep) if len(os.fsencode(p)) > name_max]
                if long:
                    raise ValueError(f"its output name {long[0]!r} is {len(os.fsencode(long[0]))} bytes, "
                                     f"longer than the file system's limit of {name_max}")
                out = resolve_output(self.outdir, rel_out)
                if out in inputs or os.path.realpath(out) in inputs:
                    raise ValueError(f"its output {out} is an input")
                if any(is_reserved_name(part) for part in rel_out.split(os.sep)):
                    raise ValueError(f"its output {rel_out} takes a name the job reserves "
                                     "(manifest, locks, topology-*.obj, faces-*.npy)")
                if out in claimed:
                    raise ValueError(f"its output {out} is already the output of {claimed[out]}")
                if out in folders or any(os.path.join(self.outdir, p) in claimed for p in parents):
                    raise ValueError(f"its output {out} collides with a folder or file of another "
                                     "input's output")
                other, whose = folded.get(name_key(rel_out), (rel_out, None))
                if other != rel_out:
                    raise ValueError(f"its output {rel_out} differs only in case from {other}, the output of "
                                     f"{whose}: one file on case-insensitive file systems")
            except ValueError as e:
                self._fail(real, str(e))
                continue
            claimed[out] = real
            folded[name_key(rel_out)] = (rel_out, real)
            folders |= {os.path.join(self.outdir, p) for p in parents}
            self.units.append(Unit(len(self.units), real, rel_out, out))

    def is_done(self, unit: Unit, fp: str) -> bool:
        """The manifest says the unit is done with these settings (fingerprint `fp`) and
        this input (size, mtime_ns, inode; with the kind's `verify` its hash too, where
        recorded), and the output (not a link) still has its size and frame count (and
        hash with `verify`)."""
        entry = self.manifest.get(unit.rel)
        if not entry or entry.get("state") != "done" or entry.get("settings") != fp:
            return False
        try:
            if unit.path is not None:
                st = os.stat(unit.path)
                if (entry.get("input_size"), entry.get("input_mtime_ns")) != (st.st_size, st.st_mtime_ns):
                    return False
                if entry.get("input_inode", st.st_ino) != st.st_ino:  # records before inodes lack it
                    return False
                if stat.S_ISDIR(st.st_mode) and entry.get("input_files") != frame_files_digest(unit.path):
                    return False
                if self.kind.verify and "input_sha256" in entry and output_hash(unit.path) != entry["input_sha256"]:
                    return False
            if os.path.islink(unit.out) or output_size(unit.out) != entry.get("size"):
                return False
            if "output_inode" in entry and not is_ours(entry, unit.out):  # replaced, even by one of its size
                return False
            if not self.kind.companions_intact(self, unit, entry):
                return False
            frames = self.kind.count_frames(unit.out)  # None: the kind records none
            if frames is not None and frames != entry.get("frames"):
                return False
            return not self.kind.verify or output_hash(unit.out) == entry.get("sha256")
        except (OSError, ValueError):
            return False


def _name_max(folder: str) -> int:
    """The longest file name the file system of `folder` takes, in bytes."""
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return NAME_MAX


def _parents(rel):
    """The folders above `rel`, nearest first."""
    head = os.path.dirname(rel)
    while head:
        yield head
        head = os.path.dirname(head)
