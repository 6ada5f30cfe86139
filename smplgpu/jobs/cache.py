"""`smplgpu cache`: motion files in, one vertex cache per sequence out, mirroring the
input tree. The job is plan -> read -> pack -> compute -> write:

- plan: resolve every path, take the job's lock on the output folder, read the
  manifest, remove dead jobs' temporaries, and make one unit per sequence (or say why
  an input has none: a collision, an output outside -o, a shape-only file);
- read: a unit is claimed (its lock) just before its file is read, so jobs sharing a
  folder share the work; frames are resampled and mapped onto the chosen model;
- pack/compute: frames of many sequences in fixed batches through the engine;
- write: frames streamed into the unit's temporary, which is renamed into place and
  recorded in the manifest when complete.

One failure policy: what belongs to one input (a bad file, an output that cannot be
written) fails that input, named, and the job goes on (`--strict` stops); everything
else (settings, a full disk, an unusable output folder) stops the job with one line."""
from __future__ import annotations

import collections
import concurrent.futures
import hashlib
import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.atomic import (
    atomic_write,
    disk_full_kind,
    fsync_dir,
    holds_bytes,
    is_disk_full,
    remove_path,
    temporary_path,
)
from ..core.rotations import axis_angle_from_matrix, rodrigues
from ..engine import Engine
from ..formats.motion import (
    FPS_RANGE,
    READERS,
    MotionError,
    NotASequence,
    estimate_frames,
    fps_in_range,
    is_shape_only_name,
    pose_for_model,
    read_motion,
    resample,
)
from ..formats.writers import FORMATS, UP_AXES, is_reserved_name, output_hash, output_size, topology_bytes
from .files import JobLock, find_files, free_bytes, is_inside, prepare_output_folder, resolve_output
from .fingerprint import compute_identity, digest
from .library import ModelLibrary
from .manifest import Manifest
from .scheduler import FramePacker, Pipeline

MOTION_EXTENSIONS = tuple(READERS)  # the formats motion.read_motion knows
MAX_BATCH = 1 << 20
MANIFEST = "manifest.jsonl"
UP_CHOICES = ("source",) + UP_AXES
# Rotations taking coordinates from one up axis to the other: Z-up to Y-up is
# (x, y, z) -> (x, z, -y).
_UP_ROTATION = {("z", "y"): np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
                ("y", "z"): np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])}


LANE_BATCHES = 2  # batches the writer lanes may hold at once, beyond the pipeline's own


def writer_lanes(s) -> int:
    """Threads writing outputs: --writers, or one for USD (pxr authoring stays on one thread)."""
    return 1 if s.format == "usd" else s.writers


def default_writers() -> int:
    """Writer lanes (a sequence always on the same one; USD: one): one per 4 cores, up to
    4; on 2 cores a second lane took CPU from the kernels (10-15% slower)."""
    return max(1, min(4, (os.cpu_count() or 1) // 4))


@dataclass
class CacheSettings:
    outdir: str
    model: str = "default"
    format: str = "pc2"
    fps: float | None = None
    backend: str = "auto"
    device: str | None = None
    batch: int = 1024
    dtype: str = "float32"
    workers: int = 4
    writers: int = field(default_factory=default_writers)  # threads writing outputs
    strict: bool = False
    progress: bool = True
    up: str = "source"  # "source" keeps the input's axes; "y"/"z" rotate into that convention
    verify: bool = False  # resume checks the SHA-256 of finished outputs, not only size and frames
    precision: str = "fp32"
    ray: str | None = None  # "local", "auto" or a cluster address: units run on Ray workers
    devices: tuple = ()  # several devices of this host, a worker process each


class JobError(ValueError):
    """Stops the whole job; the message is the one line the command prints."""


class InputFailed(Exception):
    """One input's failure: the job records (path, reason) and goes on."""

    def __init__(self, path, reason):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = path, reason


@dataclass
class CacheSummary:
    sequences: int = 0
    frames: int = 0
    skipped: int = 0  # already complete from an earlier run
    elsewhere: int = 0  # claimed by another job sharing the folder
    shape_only: list = field(default_factory=list)  # files holding a shape, no motion
    failures: list = field(default_factory=list)  # (path, reason)
    written: list = field(default_factory=list)  # (output, frames, fps, model key, note)
    seconds: float = 0.0
    stages: dict = field(default_factory=dict)

    workers: dict = field(default_factory=dict)  # worker -> (frames, busy seconds), distributed runs

    @property
    def ok(self) -> bool:
        return not self.failures

    def merge(self, other: "CacheSummary") -> None:
        """Add what another part of the job (a worker, a chunk) did."""
        for name in ("sequences", "frames", "elsewhere"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.shape_only += other.shape_only
        self.failures += other.failures
        self.written += other.written

    def report(self) -> str:
        rate = self.frames / self.seconds if self.seconds else 0.0
        lines = [f"{self.sequences} sequences, {self.frames} frames in {self.seconds:.1f} s "
                 f"({rate:.0f} frames/s); {self.skipped} already complete; "
                 f"{self.elsewhere} done by another job; {len(self.shape_only)} shape-only files "
                 f"skipped; {len(self.failures)} failed"]
        lines += [f"  worker {name}: {frames} frames in {busy:.1f} s ({frames / busy if busy else 0:.0f} frames/s)"
                  for name, (frames, busy) in sorted(self.workers.items())]
        if self.stages:
            lines.append("time in stages (s, work only): " + ", ".join(f"{k} {v:.2f}" for k, v in self.stages.items()))
        lines += [f"  {out}: {frames} frames at {fps:g} fps, model {key}" + (f" ({note})" if note else "")
                  for out, frames, fps, key, note in self.written]
        lines += [f"  skipped {path}: holds a shape, no motion" for path in self.shape_only]
        lines += [f"  FAILED {path}: {reason}" for path, reason in self.failures]
        return "\n".join(lines)


@dataclass
class Unit:
    """One sequence: its input (real path) and its output (relative to -o, and real)."""

    index: int
    path: str
    rel: str
    out: str


def _check_settings(s: CacheSettings):
    if s.format not in FORMATS:
        raise JobError(f"--format must be one of {sorted(FORMATS)}, got {s.format!r}")
    if s.dtype not in FORMATS[s.format].dtypes:
        raise JobError(f"--dtype {s.dtype} is not stored by --format {s.format} "
                       f"(it stores {', '.join(FORMATS[s.format].dtypes)}); float16 is for --format npy")
    if not 1 <= s.batch <= MAX_BATCH:
        raise JobError(f"--batch must be between 1 and {MAX_BATCH}, got {s.batch}")
    if not 1 <= s.workers <= 256:
        raise JobError(f"--workers must be between 1 and 256, got {s.workers}")
    if not 1 <= s.writers <= 64:
        raise JobError(f"--writers must be between 1 and 64, got {s.writers}")
    if s.fps is not None and not fps_in_range(s.fps):
        raise JobError(f"--fps must be a rate between {FPS_RANGE[0]:g} and {FPS_RANGE[1]:g}, got {s.fps}")
    if s.up not in UP_CHOICES:
        raise JobError(f"--up must be one of {UP_CHOICES}, got {s.up!r}")
    if s.devices and s.device:
        raise JobError(f"--devices and --device exclude each other, got --device {s.device}")


def _check_memory(s: CacheSettings, model):
    """The scheduler's bound on vertex buffers (see scheduler.py) against this machine."""
    lanes = writer_lanes(s)
    # queue_depth 2, one handed to the lanes and LANE_BATCHES more in them, two a lane
    # held by its writer's hash thread, one finished and one in flight on the device
    batches = 2 + 1 + LANE_BATCHES + 2 * lanes + 2
    need = batches * s.batch * model.n_verts * 3 * 4
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > total // 2:
        fits = max(1, (total // 2) // (batches * model.n_verts * 3 * 4))
        raise JobError(f"--batch {s.batch} needs about {need / 2**30:.1f} GiB of vertex buffers for a "
                       f"{model.n_verts}-vertex model; at most --batch {fits} fits in half of this "
                       f"machine's {total / 2**30:.0f} GiB")


def fingerprint(s: CacheSettings, library: ModelLibrary, identity: dict) -> str:
    """Everything that changes an output's bytes (`identity`: what computes them, see
    smplgpu.fingerprint); a resume redoes units made otherwise."""
    return digest({"format": s.format, "fps": s.fps, "dtype": s.dtype, "up": s.up,
                   "model": library.fingerprint(), "compute": identity})


def find_motion_files(specs):
    """(real path, real root, path relative to root) of the motion files `specs` name."""
    return find_files(specs, lambda name: name.lower().endswith(MOTION_EXTENSIONS) and not name.startswith("."))


class _Plan:
    """Resolved paths, locks, manifest and the units still to do, for a job that makes
    one output per input sequence (cache, fit): `discover(specs)` finds the inputs,
    `output_rel(rel)` names each one's output, `count_frames(path)` reads an output's
    frame count back for the resume check."""

    def __init__(self, specs, s, job="cache", discover=find_motion_files, output_rel=None, count_frames=None):
        self.s, self.specs, self.job = s, specs, job
        self.library = ModelLibrary(s.model)  # models are checked before anything is touched
        self.output_rel = output_rel or (lambda rel: os.path.splitext(rel)[0] + FORMATS[s.format].suffix)
        self.count_frames = count_frames or FORMATS[s.format].count_frames
        found = discover(specs)
        self.outdir = prepare_output_folder(s.outdir)
        self.summary = CacheSummary()
        inputs = self._inputs(found)  # refused before the job leaves anything in the folder
        self.lock = JobLock(self.outdir)
        try:
            self.manifest = Manifest(self.outdir, job)
            self._make_units(found, inputs)
        except BaseException:
            self.lock.close()
            raise

    def _fail(self, path, reason):
        if self.s.strict:
            raise JobError(f"{path}: {reason}")
        self.summary.failures.append((path, reason))

    def _inputs(self, found) -> set:
        """The real paths of the inputs; files under -o that a job of this project wrote
        are outputs, not inputs, and any other input under -o refuses the job."""
        recorded = set()
        if os.path.isfile(os.path.join(self.outdir, MANIFEST)) and any(is_inside(r, self.outdir) for r, _, _ in found):
            earlier = Manifest(self.outdir, self.job, readonly=True)
            earlier.close()
            recorded = {r.get("output") for r in earlier.entries.values()}
        inputs = set()
        for real, root, rel in found:
            if is_inside(real, self.outdir):
                rel_here = os.path.relpath(real, self.outdir)
                if rel_here in recorded or is_reserved_name(os.path.basename(real)) \
                        or rel_here.split(os.sep)[0].startswith(".smplgpu"):
                    continue  # an output of a job of this project, not an input
                raise JobError(f"-o {self.s.outdir!r} lies in the input tree and input {real} lies "
                               "under it; choose an output folder that holds no inputs")
            inputs.add(real)
        if not inputs and not any(is_shape_only_name(os.path.basename(r)) for r, _, _ in found):
            raise JobError("no input files found in " + ", ".join(map(str, self.specs)))
        return inputs

    def _make_units(self, found, inputs):
        self.lock.remove_dead_temporaries()
        self.units, claimed, folders = [], {}, set()
        for real, root, rel in found:
            if real not in inputs:
                continue
            if is_shape_only_name(os.path.basename(real)):
                self.summary.shape_only.append(real)
                continue
            rel_out = self.output_rel(rel)
            parents = {os.path.dirname(rel_out)} | {p for p in _parents(rel_out)}
            try:
                if rel_out.split(os.sep)[0] == "..":
                    raise ValueError(f"its output {rel_out} would lie outside the output folder")
                out = resolve_output(self.outdir, rel_out)
                if out in inputs:
                    raise ValueError(f"its output {out} is an input")
                if any(is_reserved_name(part) for part in rel_out.split(os.sep)):
                    raise ValueError(f"its output {rel_out} takes a name the job reserves "
                                     "(manifest, locks, topology-*.obj, faces-*.npy)")
                if out in claimed:
                    raise ValueError(f"its output {out} is already the output of {claimed[out]}")
                if out in folders or any(os.path.join(self.outdir, p) in claimed for p in parents):
                    raise ValueError(f"its output {out} collides with a folder or file of another "
                                     "input's output")
            except ValueError as e:
                self._fail(real, str(e))
                continue
            claimed[out] = real
            folders |= {os.path.join(self.outdir, p) for p in parents if p}
            self.units.append(Unit(len(self.units), real, rel_out, out))

    def is_ours(self, rel_out: str) -> bool:
        """Whether a file at output `rel_out` was written by a job of this project: the
        manifest records it. (A record lost to damage is not trusted: the output is
        recomputed and kept only if identical, see `_Job._commit`.)"""
        return self.manifest.get(rel_out) is not None

    def is_done(self, unit: Unit, fp: str) -> bool:
        """The manifest says the unit is done with these settings and this input, and the
        output still has its size and frame count (and hash with --verify)."""
        entry = self.manifest.get(unit.rel)
        if not entry or entry.get("state") != "done" or entry.get("settings") != fp:
            return False
        try:
            st = os.stat(unit.path)
            if (entry.get("input_size"), entry.get("input_mtime_ns")) != (st.st_size, st.st_mtime_ns):
                return False
            if output_size(unit.out) != entry.get("size"):
                return False
            if self.count_frames(unit.out) != entry.get("frames"):
                return False
            return not self.s.verify or output_hash(unit.out) == entry.get("sha256")
        except (OSError, ValueError):
            return False


def _parents(rel):
    head = os.path.dirname(rel)
    while head:
        yield head
        head = os.path.dirname(head)


@dataclass
class _Prepared:
    """A unit's frames, ready to pack, and what its writer needs to know."""

    unit: Unit
    pose: np.ndarray
    betas: np.ndarray
    trans: np.ndarray
    fps: float
    key: str
    note: str
    up: str  # the axis the output's coordinates have up
    n_frames: int = 0

    def __post_init__(self):
        self.n_frames = self.pose.shape[0]


def _reorient(pose, trans, betas, model, rotation):
    """The same motion with world coordinates rotated: the root turns with it and trans
    moves so that the rotation is about the world origin (the root joint j0 is where
    the root rotation acts), which rotates every vertex exactly."""
    j0 = model.J_template[0].astype(np.float64) + model.J_shapedirs[0].astype(np.float64) @ betas
    pose = pose.copy()
    pose[:, :3] = axis_angle_from_matrix(rotation @ rodrigues(pose[:, :3]))
    return pose, (trans + j0) @ rotation.T - j0


class LocalLedger:
    """Where a job on this machine claims units and records them: its locks and the
    manifest, shared with other jobs on the folder."""

    def __init__(self, plan: _Plan, fp: str):
        self.plan, self.fp, self.job_id = plan, fp, plan.lock.id
        self.mutex = threading.Lock()  # manifest and locks are shared by the job's threads

    def claim(self, unit: Unit) -> str:
        """"ok", or why the unit is not this job's to do now: "busy" (another live job
        holds it: try again later) or "elsewhere" (another job finished it)."""
        with self.mutex:
            if not self.plan.lock.claim(unit.rel):
                return "busy"
            self.plan.manifest.refresh()
            if self.plan.is_done(unit, self.fp):
                self.plan.lock.release(unit.rel)
                return "elsewhere"
            return "ok"

    def release(self, unit: Unit) -> None:
        with self.mutex:
            self.plan.lock.release(unit.rel)

    def may_replace(self, rel: str) -> bool:
        with self.mutex:
            return self.plan.is_ours(rel)

    def recorded(self, rel: str):
        with self.mutex:
            return self.plan.manifest.get(rel)

    def record(self, rel: str, **record) -> None:
        with self.mutex:
            self.plan.manifest.append(rel, **record)


class _Job:
    """The state one run shares between its reader threads, its compute thread (through
    the pipeline) and its writer thread. `ledger` claims and records units: the local
    locks and manifest, or (on a worker of a distributed run) the driver's."""

    def __init__(self, s: CacheSettings, outdir: str, library: ModelLibrary, fp: str, ledger, bar, engines):
        self.s, self.outdir, self.library, self.fp, self.ledger, self.bar = s, outdir, library, fp, ledger, bar
        self.summary = CacheSummary()
        self.engines = engines  # topology (its first model's key) -> Engine of its models
        self.models = {}
        self.meta = {}  # unit index -> its _Prepared (arrays dropped once packed)
        self.open = {}  # unit index -> writer
        self.failed = set()
        self.topology_done = set()
        self.busy = []  # units another live job held when this one came to them
        self.mutex = threading.Lock()  # the summary is shared by the threads
        self.topology_mutex = threading.Lock()  # two lanes may open outputs in one folder
        self.lanes = writer_lanes(s)
        self.lane_threads = None  # one single-thread executor a lane, of the `_stream` call running
        self.in_lanes = collections.deque()  # batches the lanes still write: [their futures]
        self.lane_busy = [0.0] * self.lanes  # seconds each lane spent writing
        self.stopping = threading.Event()  # the job fails: the lanes write nothing more

    # --- read ---------------------------------------------------------------------

    def prepare(self, unit: Unit):
        """Claim, read, resample and map one sequence; None if there is nothing to do."""
        claim = self.ledger.claim(unit)
        if claim != "ok":
            with self.mutex:
                if claim == "busy":
                    self.busy.append(unit)
                else:
                    self.summary.elsewhere += 1
            return None
        try:
            seq = read_motion(unit.path)
            if self.s.fps:
                seq = resample(seq, self.s.fps)
            choice = self.library.choose(seq.gender, seq.model_type)
            model = choice.model
            betas = np.zeros(model.n_betas)
            n = min(model.n_betas, seq.betas.size)
            betas[:n] = seq.betas[:n]
            pose, trans = pose_for_model(seq.pose, model.joint_names), seq.trans
            target = seq.up if self.s.up == "source" else self.s.up
            if target != seq.up:
                pose, trans = _reorient(pose, trans, betas, model, _UP_ROTATION[(seq.up, target)])
            return _Prepared(unit, pose.astype(np.float32), betas.astype(np.float32),
                             trans.astype(np.float32), seq.fps, choice.key, choice.note, target), model
        except NotASequence:
            self.ledger.release(unit)
            with self.mutex:
                self.summary.shape_only.append(unit.path)
            return None
        except (MotionError, ValueError) as e:
            self.ledger.release(unit)
            raise InputFailed(unit.path, str(e).removeprefix(unit.path + ": ")) from None

    # --- compute --------------------------------------------------------------------

    def engine(self, key):
        """(engine key, the Engine, model `key`'s index in it)."""
        return topology_engine(self.engines, self.library, key, self.s)

    def start(self, batch):
        """Start a batch on its engine; the returned callable waits for its vertices."""
        pending = self.engines[batch.key].submit(batch.pose, batch.betas, batch.trans,
                                                 vertex_dtype=self.s.dtype, model=batch.model)
        return lambda: pending.result().vertices

    # --- write ----------------------------------------------------------------------

    def consume(self, batch, vertices):
        """Writer stage: hand each segment's frames to its sequence's lane (a thread of its
        own, so a sequence's frames stay in order) and go on to the next batch while the
        lanes write: one file's writing and hashing alone are slower than a fast disk,
        and a batch holds only a few sequences, so waiting for each batch's lanes kept
        most of them idle (73 % of an H100 host's disk). At most LANE_BATCHES batches
        are in the lanes at once (memory stays bounded); a lane's error comes out here,
        at most that many batches late, or from finish_lanes, and from the error on
        no lane writes more (`stopping`)."""
        lanes = {}
        for seg in batch.segments:
            lanes.setdefault(seg.seq % self.lanes, []).append(seg)
        self.in_lanes.append([self.lane_threads[lane].submit(self._write_segments, lane, segs, vertices)
                              for lane, segs in lanes.items()])
        while len(self.in_lanes) > LANE_BATCHES:
            self._written(self.in_lanes.popleft())

    def _written(self, futures):
        concurrent.futures.wait(futures)
        self.bar.update(sum(f.result() for f in futures))  # the first lane's error, if any

    def finish_lanes(self, errors=True):
        """Wait for every batch still in the lanes; with errors=False (a job already
        failing), only wait, so nothing writes while the job cleans up. A batch leaves
        `in_lanes` only once its lanes are done: a wait cut short (Ctrl-C) leaves it
        there for the wait before the outputs are aborted."""
        while self.in_lanes:
            futures = self.in_lanes[0]
            concurrent.futures.wait(futures)
            self.in_lanes.popleft()
            if errors:
                self._written(futures)

    def _write_segments(self, lane, segments, vertices) -> int:
        """One lane's segments; returns the frames written. A write error of one output
        fails that input; a full disk stops the job."""
        start = time.perf_counter()
        try:
            return self._write_lane(segments, vertices)
        except BaseException:
            self.stopping.set()  # an error of the job (a full disk, --strict): it stops here
            raise
        finally:
            self.lane_busy[lane] += time.perf_counter() - start

    def _write_lane(self, segments, vertices) -> int:
        frames = 0
        for seg in segments:
            if self.stopping.is_set():  # batches handed on before the job's error came out
                break
            if seg.seq in self.failed:
                continue
            prep = self.meta[seg.seq]
            try:
                writer = self.open.get(seg.seq) or self._open(prep)
                writer.write(vertices[seg.offset:seg.offset + seg.count])
                frames += seg.count
                if writer.written == prep.n_frames:
                    self._commit(prep, writer)
            except BaseException as e:
                writer = self.open.pop(seg.seq, None)
                if writer is not None:
                    writer.abort()
                if is_disk_full(e) or not isinstance(e, (OSError, ValueError)):
                    raise
                self.failed.add(seg.seq)
                self.input_failed(prep.unit, f"writing {prep.unit.out}: {_os_reason(e)}")
        return frames

    def input_failed(self, unit, reason):
        self.ledger.release(unit)
        if self.s.strict:
            raise JobError(f"{unit.path}: {reason}")
        with self.mutex:
            self.summary.failures.append((unit.path, reason))
        self.bar.set_postfix(failed=len(self.summary.failures))

    def _open(self, prep):
        folder = os.path.dirname(prep.unit.out)
        os.makedirs(folder, exist_ok=True)
        resolve_output(self.outdir, prep.unit.rel)  # a link made since the plan
        model = self.models[prep.key]
        fmt = FORMATS[self.s.format]
        with self.topology_mutex:
            if fmt.needs_topology and (folder, prep.key) not in self.topology_done:
                self._write_topology(folder, prep.key, model)
                self.topology_done.add((folder, prep.key))
        tmp = temporary_path(prep.unit.out, self.ledger.job_id)
        remove_path(tmp)  # left by an attempt of this job that died (a retried task): the unit is ours
        writer = fmt.open(tmp, prep.n_frames, model.n_verts, prep.fps, model.faces, self.s.dtype, prep.up)
        self.open[prep.unit.index] = writer
        return writer

    def _write_topology(self, folder, key, model):
        """The rest mesh and faces beside point-only caches; a file of that name that no
        job of this project wrote is left alone and fails the input."""
        for name, data in topology_bytes(key, model).items():
            path = os.path.join(folder, name)
            rel = os.path.relpath(path, self.outdir)
            digest = hashlib.sha256(data).hexdigest()
            entry = self.ledger.recorded(rel)
            if os.path.lexists(path):
                if (entry or {}).get("sha256", digest) == digest and holds_bytes(path, data):
                    continue
                if not self.ledger.may_replace(rel):
                    raise ValueError(f"{path} exists and was not written by smplgpu: it is not replaced")
            atomic_write(path, lambda f, d=data: f.write(d), self.ledger.job_id)
            self.ledger.record(rel, output=rel, state="done", kind="topology", sha256=digest, size=len(data))

    def _commit(self, prep, writer):
        """Make the finished temporary the output: recorded as being written (so a rerun
        knows the path holds a project output), renamed into place, recorded as done."""
        unit = prep.unit
        digest = writer.finish()
        del self.open[unit.index]
        st = os.stat(unit.path)
        if os.path.lexists(unit.out) and not self.ledger.may_replace(unit.rel):
            same = _same_output(unit.out, writer.tmp, digest)
            remove_path(writer.tmp)
            if not same:
                raise ValueError(f"{unit.out} exists and was not written by smplgpu (the manifest has no "
                                 "record of it): it is not replaced")
        else:
            self.ledger.record(unit.rel, output=unit.rel, state="writing", job_id=self.ledger.job_id)
            _replace(writer.tmp, unit.out, temporary_path(unit.out + ".old", self.ledger.job_id))
        self.ledger.record(unit.rel, output=unit.rel, state="done", input=unit.path, input_size=st.st_size,
                           input_mtime_ns=st.st_mtime_ns, settings=self.fp, sha256=digest,
                           size=output_size(unit.out), frames=prep.n_frames, fps=prep.fps, model=prep.key)
        self.ledger.release(unit)
        with self.mutex:
            self.summary.sequences += 1
            self.summary.frames += prep.n_frames
            self.summary.written.append((unit.rel, prep.n_frames, prep.fps, prep.key, prep.note))

    def abort(self):
        for writer in list(self.open.values()):
            writer.abort()
        self.open.clear()


def topology_engine(engines, library, key, s):
    """(engine key, Engine, index) for model `key`: one engine per topology, holding
    every library model of it (female, male, neutral of a family), so frames of all of
    them share batches and launches; made on first use and kept in `engines`."""
    group = library.same_topology(key)
    first = next(iter(group))
    if first not in engines:
        engines[first] = Engine(group, backend=s.backend, device=s.device, precision=s.precision)
    return first, engines[first], list(group).index(key)


def _same_output(out, tmp, digest) -> bool:
    """Whether an unrecorded output already holds exactly what was computed (a record lost
    to a damaged manifest): then it is kept and recorded, never replaced."""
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


def _os_reason(e) -> str:
    if isinstance(e, OSError) and e.strerror:
        return f"{e.strerror}" + (f" ({e.filename})" if e.filename else "")
    return str(e)


def run_cache(motion_specs, settings: CacheSettings) -> CacheSummary:
    """Write one cache per motion sequence; returns the summary (failures listed). With
    `settings.ray` or `settings.devices`, units run on workers (smplgpu.distributed)."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    _check_settings(settings)
    plan = _Plan(motion_specs, settings)
    summary = plan.summary
    try:
        first = plan.library.choose("neutral", "smpl")
        _check_memory(settings, first.model)
        pool = engines = None
        if settings.ray or settings.devices:
            from .distributed import start_pool
            pool = start_pool(settings.ray, settings.devices, settings.backend)
            identity = pool.identity(settings, first)
        else:
            engines = {}
            identity = compute_identity(topology_engine(engines, plan.library, first.key, settings)[1])
        fp = fingerprint(settings, plan.library, identity)
        todo = []
        for unit in plan.units:
            if plan.is_done(unit, fp):
                summary.skipped += 1
            else:
                todo.append(unit)
        bar = tqdm(total=sum(estimate_frames(u.path, settings.fps) for u in todo), unit="frame",
                   unit_scale=True, desc="cache", disable=None if settings.progress else True,
                   dynamic_ncols=True)
        try:
            ledger = LocalLedger(plan, fp)
            if pool is not None:
                stages = pool.run_cache(plan, ledger, todo, bar)
            else:
                job = _Job(settings, plan.outdir, plan.library, fp, ledger, bar, engines)
                try:
                    stages = until_done(todo, lambda units: _stream(job, units), lambda: job.busy)
                finally:
                    summary.merge(job.summary)
        finally:
            bar.close()
            if pool is not None:
                pool.close()
    finally:
        plan.manifest.close()
        plan.lock.close()
    summary.seconds = time.perf_counter() - t_start
    summary.stages = stages
    return summary


def until_done(units, run, busy, poll=0.2) -> dict:
    """run(units), then again for those another live job held (busy() lists them), until
    none is left: each ends done by this job or by the other, or is taken over when the
    other dies (its lock frees). No lock is held while waiting, so two jobs that wait on
    each other's units cannot deadlock. Returns the stage times, summed."""
    stages: dict = {}
    while units:
        busy().clear()
        for k, v in run(units).items():
            stages[k] = stages.get(k, 0.0) + v
        units = list(busy())
        if units:
            time.sleep(poll)
    return stages


def _stream(job: _Job, todo) -> dict:
    """Read ahead on a thread pool, pack, compute and write; returns the stage times."""
    job.lane_threads = [concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"write{i}")
                        for i in range(job.lanes)]
    job.lane_busy = [0.0] * job.lanes  # this call's: until_done adds the rounds up
    try:
        return _stream_through(job, todo, Pipeline(job.start, job.consume))
    finally:
        for lane in job.lane_threads:
            lane.shutdown(wait=True)


def _stream_through(job: _Job, todo, pipeline) -> dict:
    s = job.s
    packers, read_time = {}, 0.0
    try:
        with concurrent.futures.ThreadPoolExecutor(s.workers, thread_name_prefix="read") as pool:
            def load(unit):
                t0 = time.perf_counter()
                try:
                    return job.prepare(unit), time.perf_counter() - t0
                except InputFailed as e:
                    return e, time.perf_counter() - t0

            ahead = 2 * s.workers  # sequences read ahead: bounds reader memory
            futures = [pool.submit(load, u) for u in todo[:ahead]]
            for i in range(len(todo)):
                if i + ahead < len(todo):
                    futures.append(pool.submit(load, todo[i + ahead]))
                result, seconds = futures[i].result()
                futures[i] = None
                read_time += seconds
                if result is None:
                    continue
                if isinstance(result, InputFailed):
                    job.input_failed(todo[i], result.reason)
                    continue
                prep, model = result
                job.models[prep.key] = model
                job.meta[prep.unit.index] = prep
                key, engine, index = job.engine(prep.key)
                if key not in packers:
                    packers[key] = FramePacker(key, s.batch, prep.pose.shape[1], engine.model.n_betas,
                                               mixed=len(engine.models) > 1)
                for batch in packers[key].add(prep.unit.index, prep.pose, prep.betas, prep.trans, index):
                    pipeline.submit(batch)
                prep.pose = prep.betas = prep.trans = None  # packed: the writer needs no arrays
        for packer in packers.values():
            last = packer.flush()
            if last is not None:
                pipeline.submit(last)
        pipeline.close()
        job.finish_lanes()
    except BaseException as e:
        pipeline.error = pipeline.error or RuntimeError("stopped")
        job.stopping.set()
        try:
            pipeline.close()
        except BaseException:
            pass
        job.finish_lanes(errors=False)  # no lane writes while the outputs are aborted
        job.abort()
        if is_disk_full(e):
            raise JobError(disk_full_message(job.outdir, e, job.bar, job.models.values(), job.s.dtype)) from None
        raise
    # the write stage only hands batches to the lanes: their own work is the writing
    return {"read (summed over readers)": read_time, "compute": pipeline.timings()["compute"],
            "write (summed over lanes)": sum(job.lane_busy)}


def disk_full_message(outdir, e, bar, models=(), dtype=None) -> str:
    """The one line a job stops with on a full disk (or past a file-size limit); with
    `models` and `dtype`, the progress bar counts frames and the vertex bytes still to
    write are estimated (a fit's bar counts sequences: no estimate)."""
    what = disk_full_kind(e)
    model = next(iter(models), None)
    need = ""
    if model is not None and dtype is not None:
        remaining = bar.total - bar.n if bar.total else 0
        need = (", the outputs still to write need about "
                f"{remaining * model.n_verts * 3 * np.dtype(dtype).itemsize / 2**20:.0f} MiB")
    return (f"{what} while writing under {outdir}: {free_bytes(outdir) / 2**20:.0f} MiB free{need}; "
            "this job's temporaries are removed and a rerun finishes the rest")
