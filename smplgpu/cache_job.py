"""`smplgpu cache`: motion files in, one vertex cache per sequence out, mirroring the
input tree; atomic outputs, a manifest for resuming, a progress bar and a summary."""
from __future__ import annotations

import concurrent.futures
import glob
import hashlib
import json
import os
import time
from dataclasses import dataclass, field

import numpy as np

from .engine import Engine
from .library import ModelLibrary
from .motion import READERS, MotionError, estimate_frames, pose_for_model, read_motion, resample
from .scheduler import FramePacker, Pipeline
from .writers import EXTENSIONS, FORMATS, open_writer, remove_temporaries, write_topology

MOTION_EXTENSIONS = tuple(READERS)  # the formats motion.read_motion knows
# AMASS keeps a subject's shape in shape.npz beside its sequences: not a sequence.
NOT_SEQUENCES = ("shape.npz",)
MANIFEST = "manifest.jsonl"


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
    strict: bool = False
    progress: bool = True


@dataclass
class CacheSummary:
    sequences: int = 0
    frames: int = 0
    skipped: int = 0  # already complete from an earlier run
    failures: list = field(default_factory=list)  # (path, message)
    seconds: float = 0.0
    stages: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failures

    def report(self) -> str:
        rate = self.frames / self.seconds if self.seconds else 0.0
        lines = [f"{self.sequences} sequences, {self.frames} frames in {self.seconds:.1f} s "
                 f"({rate:.0f} frames/s); {self.skipped} already complete; "
                 f"{len(self.failures)} failed"]
        if self.stages:
            lines.append("time in stages (s): " + ", ".join(f"{k} {v:.2f}" for k, v in self.stages.items()))
        lines += [f"  FAILED {path}: {msg}" for path, msg in self.failures]
        return "\n".join(lines)


def find_motion_files(specs, outdir=None):
    """(path, root) for each motion file named by `specs`: files, folders (recursive) or
    globs; outputs mirror paths relative to root. Sorted, without duplicates."""
    found = {}
    out = os.path.abspath(outdir) if outdir else None
    for spec in specs:
        spec = os.fspath(spec)
        if any(c in spec for c in "*?["):
            prefix = spec[: min(spec.index(c) for c in "*?[" if c in spec)]
            root = prefix if prefix.endswith(os.sep) else os.path.dirname(prefix)
            paths = [p for p in glob.glob(spec, recursive=True) if os.path.isfile(p)]
        elif os.path.isdir(spec):
            root = spec
            paths = [os.path.join(d, f) for d, _, fs in os.walk(spec) for f in fs]
        elif os.path.isfile(spec):
            root, paths = os.path.dirname(spec), [spec]
        else:
            raise ValueError(f"MOTION {spec!r}: no such file, folder or matching glob")
        for p in paths:
            ap = os.path.abspath(p)
            if (out and ap.startswith(out + os.sep)) or not p.lower().endswith(MOTION_EXTENSIONS) \
                    or os.path.basename(p) in NOT_SEQUENCES or os.path.basename(p).startswith("."):
                continue
            found.setdefault(ap, os.path.abspath(root or "."))
    return sorted(found.items())


def output_path(outdir, path, root, fmt):
    rel = os.path.splitext(os.path.relpath(path, root))[0]
    return os.path.join(outdir, rel + EXTENSIONS[fmt])


class Manifest:
    """Append-only JSON lines, one per finished output; a torn last line is ignored."""

    def __init__(self, outdir):
        self.path = os.path.join(outdir, MANIFEST)
        self.entries = {}
        if os.path.exists(self.path):
            with open(self.path, encoding="utf-8") as f:
                for line in f:
                    try:
                        entry = json.loads(line)
                        self.entries[entry["output"]] = entry
                    except (json.JSONDecodeError, KeyError, TypeError):
                        continue
        self.file = open(self.path, "a", encoding="utf-8")

    def is_done(self, output_rel, input_path, settings_hash, outdir):
        entry = self.entries.get(output_rel)
        if not entry:
            return False
        st = os.stat(input_path)
        return (entry.get("input_size") == st.st_size and entry.get("input_mtime_ns") == st.st_mtime_ns
                and entry.get("settings") == settings_hash
                and os.path.exists(os.path.join(outdir, output_rel)))

    def record(self, **entry):
        self.entries[entry["output"]] = entry
        self.file.write(json.dumps(entry, sort_keys=True) + "\n")
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self):
        self.file.close()


def _settings_hash(settings: CacheSettings, library: ModelLibrary) -> str:
    what = {"format": settings.format, "fps": settings.fps, "dtype": settings.dtype,
            "model": library.fingerprint()}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def _check_settings(s: CacheSettings):
    if s.format not in FORMATS:
        raise ValueError(f"--format must be one of {FORMATS}, got {s.format!r}")
    if s.dtype not in ("float32", "float16"):
        raise ValueError(f"--dtype must be float32 or float16, got {s.dtype!r}")
    if s.dtype == "float16" and s.format != "npy":
        raise ValueError(f"--dtype float16 is for --format npy; {s.format} stores float32")
    if s.batch < 1 or s.workers < 1:
        raise ValueError(f"--batch and --workers must be >= 1, got {s.batch} and {s.workers}")
    if s.fps is not None and not s.fps > 0:
        raise ValueError(f"--fps must be positive, got {s.fps}")


class _Job:
    """The state one run shares between the main thread and the writer thread."""

    def __init__(self, settings, manifest, settings_hash, summary, bar):
        self.s, self.manifest = settings, manifest
        self.settings_hash, self.summary, self.bar = settings_hash, summary, bar
        self.engines, self.models, self.open = {}, {}, {}  # key -> Engine / BodyModel; seq -> writer
        self.meta = {}  # seq -> (path, output, n_frames, fps, key)
        self.topology_done = set()

    def engine(self, key):
        if key not in self.engines:
            self.engines[key] = Engine(self.models[key], backend=self.s.backend, device=self.s.device)
        return self.engines[key]

    def start(self, batch):
        """Start a batch on its engine; the returned callable waits for its vertices."""
        pending = self.engine(batch.key).submit(batch.pose, batch.betas, batch.trans,
                                                vertex_dtype=self.s.dtype)
        return lambda: pending.result().vertices

    def consume(self, batch, vertices):
        """Writer thread: hand each segment's frames to its sequence's writer."""
        for seg in batch.segments:
            path, out, n_frames, fps, key = self.meta[seg.seq]
            writer = self.open.get(seg.seq)
            if writer is None:
                folder = os.path.dirname(out)
                if self.s.format in ("pc2", "mdd", "npy") and (folder, key) not in self.topology_done:
                    write_topology(folder, key, self.models[key])
                    self.topology_done.add((folder, key))
                writer = self.open[seg.seq] = open_writer(
                    self.s.format, out, n_frames, self.models[key].n_verts, fps,
                    self.models[key].faces, np.dtype(self.s.dtype))
            writer.write(vertices[seg.offset:seg.offset + seg.count])
            self.bar.update(seg.count)
            if writer.written == n_frames:
                digest = writer.close()
                del self.open[seg.seq]
                st = os.stat(path)
                self.manifest.record(
                    input=path, input_size=st.st_size, input_mtime_ns=st.st_mtime_ns,
                    settings=self.settings_hash, output=os.path.relpath(out, self.s.outdir),
                    sha256=digest, frames=n_frames, fps=fps, model=key)
                self.summary.sequences += 1
                self.summary.frames += n_frames

    def abort(self):
        for writer in self.open.values():
            writer.abort()
        self.open.clear()


def run_cache(motion_specs, settings: CacheSettings) -> CacheSummary:
    """Write one cache per motion sequence; returns the summary (failures listed)."""
    from tqdm import tqdm

    _check_settings(settings)
    t_start = time.perf_counter()
    os.makedirs(settings.outdir, exist_ok=True)
    remove_temporaries(settings.outdir)
    files = find_motion_files(motion_specs, settings.outdir)
    if not files:
        raise ValueError(f"MOTION {list(motion_specs)}: no motion files ({', '.join(MOTION_EXTENSIONS)})")
    library = ModelLibrary(settings.model)
    manifest = Manifest(settings.outdir)
    settings_hash = _settings_hash(settings, library)
    summary = CacheSummary()
    todo, claimed = [], {}
    for path, root in files:
        out = output_path(settings.outdir, path, root, settings.format)
        if out in claimed:  # e.g. a.npz and a.npy side by side, or two roots
            message = f"its output {out} is already the output of {claimed[out]}"
            if settings.strict:
                raise ValueError(f"{path}: {message}")
            summary.failures.append((path, message))
            continue
        claimed[out] = path
        if manifest.is_done(os.path.relpath(out, settings.outdir), path, settings_hash, settings.outdir):
            summary.skipped += 1
        else:
            todo.append((path, out))
    total = sum(estimate_frames(p, settings.fps) for p, _ in todo)
    bar = tqdm(total=total, unit="frame", unit_scale=True, desc="cache", disable=None if settings.progress else True,
               dynamic_ncols=True)
    job = _Job(settings, manifest, settings_hash, summary, bar)
    packers = {}
    read_time = 0.0
    pipeline = Pipeline(job.start, job.consume)
    try:
        with concurrent.futures.ThreadPoolExecutor(settings.workers, thread_name_prefix="read") as pool:
            def load(item):
                t0 = time.perf_counter()
                path, out = item
                seq = read_motion(path)
                if settings.fps:
                    seq = resample(seq, settings.fps)
                return seq, out, time.perf_counter() - t0

            ahead = 2 * settings.workers  # sequences read ahead: bounds reader memory
            futures = [pool.submit(load, item) for item in todo[:ahead]]
            for i in range(len(todo)):
                if i + ahead < len(todo):
                    futures.append(pool.submit(load, todo[i + ahead]))
                try:
                    seq, out, seconds = futures[i].result()
                    futures[i] = None
                    read_time += seconds
                    key, model = library.choose(seq.gender, seq.model_type)
                    pose = pose_for_model(seq.pose, model.joint_names).astype(np.float32)
                except (MotionError, ValueError) as e:
                    summary.failures.append((todo[i][0], str(e).removeprefix(todo[i][0] + ": ")))
                    bar.set_postfix(failed=len(summary.failures))
                    if settings.strict:
                        raise
                    continue
                job.models[key] = model
                betas = np.zeros(model.n_betas, np.float32)
                n = min(model.n_betas, seq.betas.size)
                betas[:n] = seq.betas[:n]
                job.meta[i] = (todo[i][0], out, seq.n_frames, seq.fps, key)
                if key not in packers:
                    packers[key] = FramePacker(key, settings.batch, pose.shape[1], model.n_betas)
                for batch in packers[key].add(i, pose, betas, seq.trans.astype(np.float32)):
                    pipeline.submit(batch)
        for packer in packers.values():
            last = packer.flush()
            if last is not None:
                pipeline.submit(last)
        pipeline.close()
    except BaseException:
        pipeline.error = pipeline.error or RuntimeError("stopped")
        try:
            pipeline.close()
        except BaseException:
            pass
        job.abort()
        raise
    finally:
        bar.close()
        manifest.close()
    summary.seconds = time.perf_counter() - t_start
    summary.stages = {"read (summed over readers)": read_time, **pipeline.timings()}
    return summary
