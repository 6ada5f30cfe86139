"""`smplgpu cache`: motion files in, one vertex cache per sequence out, mirroring the
input tree. The job is plan -> read -> pack -> compute -> write:

- plan: resolve every path, take the job's lock on the output folder, read the
  manifest, remove dead jobs' temporaries, and make one unit per sequence (or say why
  an input has none: a collision, an output outside -o, a shape-only file);
- read: a unit is claimed (its lock) just before its file is read, so jobs sharing a
  folder share the work; frames are resampled and mapped onto the chosen model;
- pack/compute: frames of many sequences in fixed batches through the engine;
- write: frames streamed into the unit's temporary, which is renamed into place and
  recorded in the manifest when complete (jobs.commit).

The plan, claims, fingerprint and resume are the job protocol's (jobs.run.run_job);
this module is the kind (`CacheJob`) and its read/pack/compute/write stream.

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

from ..core.atomic import holds_bytes, is_disk_full, remove_path, temporary_path
from ..core.rotations import axis_angle_from_matrix, rodrigues
from ..engine import Engine
from ..formats.motion import (
    READERS,
    MotionError,
    NotASequence,
    estimate_frames,
    pose_for_model,
    read_motion,
    resample,
)
from ..formats.writers import FORMATS, UP_AXES, topology_bytes, topology_names
from .commit import InputChanged, commit_bytes, commit_temporary, input_identity, is_ours
from .errors import InputFailed, JobError, disk_full_message, os_reason
from .files import find_files, resolve_output
from .kind import JobKind
from .library import ModelLibrary
from .manifest import SHARED_FILE_KIND
from .plan import Unit
from .run import run_job
from .scheduler import FramePacker, Pipeline
from .settings import DEFAULT_RAY_TIMEOUT, JobSettings
from .summary import JobSummary

MOTION_EXTENSIONS = tuple(READERS)  # the formats motion.read_motion knows
MAX_BATCH = 1 << 20
MAX_WORKERS = 256
UP_CHOICES = ("source",) + UP_AXES
# Rotations taking coordinates from one up axis to the other: Z-up to Y-up is
# (x, y, z) -> (x, z, -y).
_UP_ROTATION = {("z", "y"): np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
                ("y", "z"): np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])}


LANE_BATCHES = 2  # batches the writer lanes may hold at once, beyond the pipeline's own
# Work handed to a worker of a distributed run at once: enough frames for a few kernel
# batches, so batches stay full and the driver hears back often.
CHUNK_BATCHES = 4


def writer_lanes(s) -> int:
    """Threads writing outputs: --writers, or one for USD (pxr authoring stays on one thread)."""
    return 1 if s.format == "usd" else s.writers


def default_writers() -> int:
    """Writer lanes (a sequence always on the same one; USD: one): one per 4 cores, up to
    4; on 2 cores a second lane took CPU from the kernels (10-15% slower)."""
    return max(1, min(4, (os.cpu_count() or 1) // 4))


@dataclass
class CacheSettings(JobSettings):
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
    ray_timeout: float = DEFAULT_RAY_TIMEOUT  # seconds a cluster address may take to answer
    devices: tuple = ()  # several devices of this host, a worker process each


    def check(self) -> None:
        if self.format not in FORMATS:
            raise JobError(f"--format must be one of {sorted(FORMATS)}, got {self.format!r}")
        if self.dtype not in FORMATS[self.format].dtypes:
            raise JobError(f"--dtype {self.dtype} is not stored by --format {self.format} "
                           f"(it stores {', '.join(FORMATS[self.format].dtypes)}); float16 is for --format npy")
        self.check_between("--batch", self.batch, 1, MAX_BATCH)
        self.check_between("--workers", self.workers, 1, MAX_WORKERS)
        if self.fps is not None:
            self.check_fps(self.fps)
        if self.up not in UP_CHOICES:
            raise JobError(f"--up must be one of {UP_CHOICES}, got {self.up!r}")
        self.check_scale_out()

    def output_settings(self) -> dict:
        return {"format": self.format, "fps": self.fps, "dtype": self.dtype, "up": self.up}


@dataclass
class CacheSummary(JobSummary):
    """Of cache and fit jobs: a unit is a sequence."""

    sequences: int = 0
    frames: int = 0
    shape_only: list = field(default_factory=list)  # files holding a shape, no motion
    written: list = field(default_factory=list)  # (output, frames, fps, model key, note)
    # components beyond the model's that were not used, over every sequence written:
    # "betas", "expression" -> (components, sequences)
    dropped: dict = field(default_factory=dict)

    def merge(self, other: "CacheSummary") -> None:
        super().merge(other)
        self.sequences += other.sequences
        self.frames += other.frames
        self.shape_only += other.shape_only
        self.written += other.written
        for name, (components, sequences) in other.dropped.items():
            self.count_dropped(name, components, sequences)

    def count_dropped(self, name: str, components: int, sequences: int = 1) -> None:
        had = self.dropped.get(name, (0, 0))
        self.dropped[name] = (had[0] + components, had[1] + sequences)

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
        if self.dropped:
            lines.append("components beyond the models' dropped: " + ", ".join(
                f"{components} {name} in {sequences} sequence{'s' if sequences != 1 else ''}"
                for name, (components, sequences) in sorted(self.dropped.items())))
        lines += [f"  {out}: {frames} frames at {fps:g} fps, model {key}" + (f" ({note})" if note else "")
                  for out, frames, fps, key, note in self.written]
        lines += [f"  skipped {path}: holds a shape, no motion" for path in self.shape_only]
        lines += [f"  FAILED {path}: {reason}" for path, reason in self.failures]
        return "\n".join(lines)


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


def find_motion_files(specs):
    """(real path, real root, path relative to root) of the motion files `specs` name."""
    return find_files(specs, lambda name: name.lower().endswith(MOTION_EXTENSIONS) and not name.startswith("."))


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
    source: dict  # the input's identity when it was read (commit.input_identity)
    expression: np.ndarray | None = None  # T×E of the model's E expression components (None: E = 0)
    dropped: dict = field(default_factory=dict)  # "betas"/"expression" -> non-zero components not used
    n_frames: int = 0

    def __post_init__(self):
        self.n_frames = self.pose.shape[0]


def fitted_components(given: np.ndarray, width: int) -> tuple[np.ndarray, int]:
    """The first `width` components of `given` (per sequence (n,) or per frame T×n;
    zeros after the given ones) and how many beyond them are not zero: those the model
    has no blend shapes for, dropped (zero ones change nothing)."""
    used = np.zeros(given.shape[:-1] + (width,))
    n = min(width, given.shape[-1])
    used[..., :n] = given[..., :n]
    beyond = given[..., width:]
    if beyond.size == 0:
        return used, 0
    return used, int(np.count_nonzero(beyond.reshape(-1, beyond.shape[-1]).any(axis=0)))


def dropped_note(dropped: dict, model) -> str:
    """What the summary says of the components dropped from one sequence."""
    has = {"betas": f"{model.n_betas} shape", "expression": f"{model.n_expressions} expression"}
    return "; ".join(f"{n} {'shape' if name == 'betas' else name} component{'s' if n != 1 else ''} dropped "
                     f"(the model has {has[name]} components)" for name, n in dropped.items())


DMPL_NOTE = "DMPL soft-tissue coefficients (dmpls) not applied: smplgpu has no DMPL model"


def _reorient(pose, trans, betas, expression, model, rotation):
    """The same motion with world coordinates rotated: the root turns with it and trans
    moves so that the rotation is about the world origin (the root joint j0 is where
    the root rotation acts, per frame where an expression moves it), which rotates
    every vertex exactly."""
    j0 = model.J_template[0].astype(np.float64) + model.J_shapedirs[0].astype(np.float64) @ betas
    if expression is not None:
        j0 = j0 + expression @ model.J_exprdirs[0].astype(np.float64).T
    pose = pose.copy()
    pose[:, :3] = axis_angle_from_matrix(rotation @ rodrigues(pose[:, :3]))
    return pose, (trans + j0) @ rotation.T - j0


class _Job:
    """The state one call of `CacheJob.work` shares between its reader threads, its
    compute thread (through the pipeline) and its writer lanes. `ledger` claims and
    records units: the local locks and manifest, or (on a worker of a distributed run)
    the driver's."""

    def __init__(self, s: CacheSettings, state: "CacheWorker", ledger, bar, summary: CacheSummary):
        self.s, self.library, self.ledger, self.bar, self.summary = s, state.library, ledger, bar, summary
        self.outdir, self.fp = ledger.outdir, ledger.fp
        self.engines = state.engines  # topology (its first model's key) -> Engine of its models
        self.models = {}
        self.meta = {}  # unit index -> its _Prepared (arrays dropped once packed)
        self.open = {}  # unit index -> writer
        self.failed = set()
        self.topology_done = set()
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
        if not self.ledger.take(unit):
            return None
        try:
            source = input_identity(unit.path, with_hash=self.s.verify)
            seq = read_motion(unit.path)
            if self.s.fps:
                seq = resample(seq, self.s.fps)
            choice = self.library.choose(seq.gender, seq.model_type)
            model = choice.model
            betas, dropped_betas = fitted_components(seq.betas, model.n_betas)
            expression, dropped_expression = None, 0
            if seq.expression is not None:
                expression, dropped_expression = fitted_components(seq.expression, model.n_expressions)
            dropped = {name: n for name, n in (("betas", dropped_betas), ("expression", dropped_expression)) if n}
            if dropped and self.s.strict:
                raise ValueError(dropped_note(dropped, model) + "; --strict refuses an input with components "
                                 "its model cannot use")
            if not model.n_expressions:
                expression = None
            pose, trans = pose_for_model(seq.pose, model.joint_names), seq.trans
            target = seq.up if self.s.up == "source" else self.s.up
            if target != seq.up:
                pose, trans = _reorient(pose, trans, betas, expression, model, _UP_ROTATION[(seq.up, target)])
            note = "; ".join(n for n in (choice.note, dropped_note(dropped, model),
                                         DMPL_NOTE if seq.has_dmpls else "") if n)
            return _Prepared(unit, pose.astype(np.float32), betas.astype(np.float32),
                             trans.astype(np.float32), seq.fps, choice.key, note, target, source,
                             None if expression is None else expression.astype(np.float32), dropped), model
        except NotASequence:
            self.ledger.release(unit)
            with self.mutex:
                self.summary.shape_only.append(unit.path)
            return None
        except (MotionError, ValueError, OSError) as e:
            self.ledger.release(unit)
            if isinstance(e, OSError) and is_disk_full(e):
                raise
            raise InputFailed(unit.path, os_reason(e).removeprefix(unit.path + ": ")) from None

    # --- compute --------------------------------------------------------------------

    def engine(self, key):
        """(engine key, the Engine, model `key`'s index in it)."""
        return topology_engine(self.engines, self.library, key, self.s)

    def start(self, batch):
        """Start a batch on its engine; the returned callable waits for its vertices.
        A batch's rows hold the pose, then the expression (`packed_frames`)."""
        engine = self.engines[batch.key]
        width = 3 * engine.model.n_joints
        expression = batch.pose[:, width:] if engine.model.n_expressions else None
        pending = engine.submit(batch.pose[:, :width], batch.betas, batch.trans, vertex_dtype=self.s.dtype,
                                model=batch.model, expression=expression)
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
                block = vertices[seg.offset:seg.offset + seg.count]
                if self.s.dtype == "float16" and not np.isfinite(block).all():
                    raise ValueError("vertices beyond float16's range (65504 m from the origin); "
                                     "use --dtype float32")
                writer = self.open.get(seg.seq) or self._open(prep)
                writer.write(block)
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
                self.input_failed(prep.unit, f"writing {prep.unit.out}: {os_reason(e)}")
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
        """The rest mesh and faces beside point-only caches, once per folder and model; a
        file of that name that no job of this project wrote is left alone and fails the
        input."""
        for name, data in topology_bytes(key, model).items():
            path = os.path.join(folder, name)
            rel = os.path.relpath(path, self.outdir)
            entry = self.ledger.recorded(rel)
            digest = hashlib.sha256(data).hexdigest()
            if entry and is_ours(entry, path) and entry.get("sha256") == digest and holds_bytes(path, data):
                continue  # written by an earlier run (a record without the file's identity is made anew)
            if entry and entry.get("state") == "done" and entry.get("sha256") != digest and os.path.lexists(path):
                # another model of this name: its caches here would be paired with this mesh
                raise ValueError(f"{path} holds the topology of another model named {key!r}, which caches "
                                 "in this folder were made with; use another -o, or give the model another name")
            commit_bytes(self.ledger, rel, path, data, mark_writing=False, kind=SHARED_FILE_KIND)

    def _commit(self, prep, writer):
        """Make the finished temporary the output (jobs.commit); a unit whose input
        changed since it was read is redone once, then fails."""
        unit = prep.unit
        digest = writer.finish()
        del self.open[unit.index]
        try:
            # the components dropped are recorded only where there were some
            dropped = {"dropped": prep.dropped} if prep.dropped else {}
            commit_temporary(self.ledger, unit.rel, unit.out, writer.tmp, digest, source=prep.source,
                             settings=self.fp, frames=prep.n_frames, fps=prep.fps, model=prep.key, **dropped)
        except InputChanged as e:
            if not self.ledger.redo(unit):
                self.failed.add(unit.index)
                self.input_failed(unit, str(e).removeprefix(unit.path + ": "))
            return
        self.ledger.release(unit)
        with self.mutex:
            self.summary.sequences += 1
            self.summary.frames += prep.n_frames
            self.summary.written.append((unit.rel, prep.n_frames, prep.fps, prep.key, prep.note))
            for name, n in prep.dropped.items():
                self.summary.count_dropped(name, n)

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
                frames = packed_frames(prep, engine.model.n_expressions)
                if key not in packers:
                    packers[key] = FramePacker(key, s.batch, frames.shape[1], engine.model.n_betas,
                                               mixed=len(engine.models) > 1)
                for batch in packers[key].add(prep.unit.index, frames, prep.betas, prep.trans, index):
                    pipeline.submit(batch)
                prep.pose = prep.betas = prep.trans = prep.expression = None  # packed: the writer needs no arrays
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
            raise JobError(disk_full_message(job.outdir, e, _bytes_still_to_write(job))) from None
        raise
    # the write stage only hands batches to the lanes: their own work is the writing
    return {"read (summed over readers)": read_time, "compute": pipeline.timings()["compute"],
            "write (summed over lanes)": sum(job.lane_busy)}


def packed_frames(prep: _Prepared, n_expressions: int) -> np.ndarray:
    """A sequence's per-frame rows as the packer takes them: the pose, then (for an
    engine with expression components) the expression, zeros where the sequence's
    model or file has fewer."""
    if not n_expressions:
        return prep.pose
    expression = np.zeros((prep.n_frames, n_expressions), np.float32)
    if prep.expression is not None:
        expression[:, :prep.expression.shape[1]] = prep.expression
    return np.concatenate([prep.pose, expression], axis=1)


def _bytes_still_to_write(job: _Job) -> int | None:
    """The vertex bytes of the outputs not yet in place: the frames of this run less
    those of the outputs committed (an output cut short is written again whole); None
    where the bar has no total (a worker of a distributed run)."""
    model = next(iter(job.models.values()), None)
    if model is None or not job.bar.total:
        return None
    return (job.bar.total - job.summary.frames) * model.n_verts * 3 * np.dtype(job.s.dtype).itemsize


@dataclass
class CacheWorker:
    """What a cache worker keeps between calls: the model library and one engine per
    topology (its first model's key -> the Engine of its models)."""

    library: ModelLibrary
    engines: dict = field(default_factory=dict)


class CacheJob(JobKind):
    """`smplgpu cache` as a kind of job (see JobKind)."""

    name = "cache"

    def discover(self) -> list:
        return find_motion_files(self.specs)

    def output_name(self, rel: str) -> str:
        return os.path.splitext(rel)[0] + FORMATS[self.settings.format].suffix

    def count_frames(self, path: str) -> int:
        return FORMATS[self.settings.format].count_frames(path)

    def companions_intact(self, plan, unit, entry) -> bool:
        """A point-only cache's topology files, beside it, as recorded: a removed or
        replaced one redoes the unit (which rewrites it, or fails the input if a file
        that is not ours took its place)."""
        if not FORMATS[self.settings.format].needs_topology:
            return True
        folder = os.path.dirname(unit.out)
        for name in topology_names(str(entry.get("model"))):
            path = os.path.join(folder, name)
            if not is_ours(plan.manifest.get(os.path.relpath(path, plan.outdir)), path):
                return False
        return True

    def prepare(self, library) -> CacheWorker:
        return CacheWorker(library)

    def identity_engine(self, state: CacheWorker):
        first = state.library.choose("neutral", "smpl")
        return topology_engine(state.engines, state.library, first.key, self.settings)[1]

    def begin(self, plan, fp: str) -> None:
        _check_memory(self.settings, plan.library.choose("neutral", "smpl").model)

    def progress(self, unit) -> int:
        return estimate_frames(unit.path, self.settings.fps)

    def chunk_size(self) -> int:
        return CHUNK_BATCHES * self.settings.batch

    def new_summary(self) -> CacheSummary:
        return CacheSummary()

    def work(self, units, ledger, state, bar, summary) -> dict:
        return _stream(_Job(self.settings, state, ledger, bar, summary), units)


def run_cache(motion_specs, settings: CacheSettings) -> CacheSummary:
    """Write one cache per motion sequence; returns the summary (failures listed). With
    `settings.ray` or `settings.devices`, units run on workers (jobs.distributed)."""
    return run_job(CacheJob(settings, motion_specs))
