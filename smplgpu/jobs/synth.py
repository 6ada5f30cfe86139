"""`smplgpu synth`: synthetic human datasets (SURREAL/BEDLAM style) as shards of plain
NumPy arrays plus a manifest. Every number of a sample is drawn from the counter-based
generator (smplgpu.counter_rng) by (seed, global sample index, draw), on the engine's
device (smplgpu.synth_device): a run killed and rerun, split across machines, or run
with another batch size, gives byte-identical shards."""
from __future__ import annotations

import dataclasses
import io
import logging
import os
import zipfile
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass

import numpy as np

from ..core.atomic import atomic_write, file_hash, holds_bytes, is_disk_full
from ..core.limits import MAX_COMPONENTS
from ..core.rotations import axis_angle_from_matrix, rodrigues
from ..formats.motion import is_shape_only_name, pose_for_model, read_motion
from ..synth.device import sampler, split_cameras
from ..synth.procedural import MOTIONS, STAND_HEIGHT, generate
from ..synth.sampling import genders, shard_files
from .cache import find_motion_files, topology_engine
from .commit import commit
from .dataset import shard_index, shard_name
from .errors import JobError, disk_full_message, os_reason
from .fingerprint import content_digests
from .kind import JobKind
from .library import ModelLibrary
from .manifest import SYNTH_FORMAT_1_NAME
from .run import run_job
from .settings import DEFAULT_RAY_TIMEOUT, JobSettings
from .summary import JobSummary

OUTPUTS = ("joints", "joints2d", "bbox", "vertices", "vertices2d")
log = logging.getLogger("smplgpu")
# of sampling and shard layout: a folder of another version is refused. 3: counter-based
# sampling on the device; gender as a code, no index array, intrinsics as focal + center
FORMAT_VERSION = 3


@dataclass
class SynthSettings(JobSettings):
    outdir: str
    count: int
    seed: int = 0
    model: str = "default"
    motion: str | None = None  # folder of motion files; None: procedural motion
    shard_size: int = 10000
    outputs: tuple = ("joints", "joints2d", "bbox")
    dtype: str = "float16"  # of vertices and vertices2d
    backend: str = "auto"
    device: str | None = None
    image_size: tuple = (512, 512)  # width, height in pixels
    batch: int = 4096
    progress: bool = True
    genders: tuple = ("female", "male")  # the mix when --model is a folder
    files_per_shard: int = 16  # motion files a shard draws its poses from
    precision: str = "fp32"
    ray: str | None = None  # "local", "auto" or a cluster address: shards run on Ray workers
    ray_timeout: float = DEFAULT_RAY_TIMEOUT  # seconds a cluster address may take to answer
    devices: tuple = ()  # several devices of this host, a worker process each
    writers: int = 2  # threads writing shards while the device computes the next
    betas: int | None = None  # shape components drawn ~N(0, 1); None: all the model's
    expressions: int | None = None  # expression components drawn; None: 10 where the model has them

    def check(self) -> None:
        self.check_between("--shard-size", self.shard_size, 1, MAX_SHARD_SIZE)
        if not 1 <= self.count <= MAX_SHARDS * self.shard_size:
            raise JobError(f"--count must be between 1 and {MAX_SHARDS} shards of --shard-size "
                           f"({MAX_SHARDS * self.shard_size}), got {self.count}")
        if not 0 <= self.seed < 2**63:
            raise JobError(f"--seed must be an integer in [0, 2**63), got {self.seed}")
        self.check_between("--batch", self.batch, 1, MAX_SHARD_SIZE)
        width, height = self.image_size
        if not (1 <= width <= MAX_IMAGE_SIZE and 1 <= height <= MAX_IMAGE_SIZE):
            raise JobError(f"--width and --height must be between 1 and {MAX_IMAGE_SIZE} pixels, "
                           f"got {width} and {height}")
        bad = [o for o in self.outputs if o not in OUTPUTS]
        if bad:
            raise JobError(f"--outputs must be among {OUTPUTS}, got {bad}")
        if self.dtype not in ("float16", "float32"):
            raise JobError(f"--dtype must be float16 or float32, got {self.dtype!r}")
        self.check_scale_out()
        if self.motion and not os.path.isdir(self.motion):
            raise JobError(f"--motion must be a folder of motion files, got {self.motion!r}")
        for option, value in (("--betas", self.betas), ("--expressions", self.expressions)):
            if value is not None:
                self.check_between(option, value, 0, MAX_COMPONENTS)

    def recorded(self) -> dict:
        """The settings as fingerprints and manifests hold them: --betas and
        --expressions only where given (datasets of earlier versions stay resumable)."""
        return {k: v for k, v in asdict(self).items() if not (k in COMPONENT_OPTIONS and v is None)}

    def components(self, model) -> tuple[int, int]:
        """(shape, expression) components drawn for an engine's `model` (or stack):
        --betas or all its shape components, --expressions or up to
        DEFAULT_EXPRESSIONS of its expression components."""
        shape = model.n_betas if self.betas is None else self.betas
        expressions = min(DEFAULT_EXPRESSIONS, model.n_expressions) if self.expressions is None else self.expressions
        return shape, expressions

    def check_model(self, key: str, model) -> None:
        """JobError unless `model` has the components --betas and --expressions ask for
        (a request beyond the model's is refused, never drawn short without a word)."""
        for option, value, has, what in (("--betas", self.betas, model.n_betas, "shape"),
                                         ("--expressions", self.expressions, model.n_expressions, "expression")):
            if value is not None and value > has:
                raise JobError(f"{option} {value}: model {key} has {has} {what} components")

    def output_settings(self) -> dict:
        """What shard contents depend on (not where or how fast they are computed; the
        backend that computes them is the fingerprint's compute identity): shards of
        equal fingerprints are byte-identical, so a resumed or split run never mixes
        backends."""
        keep = {k: v for k, v in self.recorded().items()
                if k not in ("outdir", "count", "model", "backend", "device", "batch", "progress", "ray",
                             "ray_timeout", "devices", "writers")}  # the models are the fingerprint's own part
        keep["version"] = FORMAT_VERSION
        if self.motion:  # the folder, however it is spelled, and its files by content (an edit in place too)
            keep["motion"] = os.path.realpath(self.motion)
            files = _motion_files(self.motion)
            digests = content_digests([real for real, _, _ in files], os.path.realpath(self.outdir))
            keep["motion_files"] = [(rel, sha) for (_, _, rel), sha in zip(files, digests)]
            # the digests of this fingerprint, by real path: every shard's read of a motion file
            # is checked against them (SynthJob.begin takes them; not a field: never recorded)
            self._motion_digests = {real: sha for (real, _, _), sha in zip(files, digests)}
        return keep


def _motion_files(folder):
    return [f for f in find_motion_files([folder]) if not is_shape_only_name(os.path.basename(f[0]))]


COMPONENT_OPTIONS = ("betas", "expressions")
DEFAULT_EXPRESSIONS = 10  # drawn where a model has expression components and --expressions is not given
MAX_IMAGE_SIZE = 1 << 16
CPU_VERTEX_BYTES = 8 << 20  # skinned vertices of one batch on a CPU device (_Shards._batch_size)
MAX_SHARD_SIZE = 1 << 20
MAX_SHARDS = 10_000_000


# --- sampling: smplgpu.synth_sampling is the specification, synth_device runs it ---------

def procedural_bank(seed: int, fps: float = 30.0, seconds: float = 4.0, per_kind: int = 6):
    """Frames of every procedural motion with several variations: (pose F×72, trans F×3)."""
    seqs = [generate(kind, seconds, fps, seed=seed * 1000 + k) for kind in MOTIONS for k in range(per_kind)]
    return np.concatenate([s.pose for s in seqs]), np.concatenate([s.trans for s in seqs])


_Z_UP_TO_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # -90° about X


_warned: set = set()


def _unchanged(path, want: str) -> None:
    """JobError unless motion file `path` holds the bytes of SHA-256 `want` (the run's
    fingerprint's digest of it)."""
    try:
        same = file_hash(path) == want
        why = "its content is not the one this run's fingerprint holds"
    except OSError as e:
        same, why = False, os_reason(e)
    if not same:
        raise JobError(f"{path}: changed while the job ran ({why}); the shards written so far hold its "
                       "earlier content: restore it, or run into a new -o")


def _read_motion_as_fingerprinted(path, digests):
    """read_motion(path); with `digests` (real path -> SHA-256 of the run's fingerprint),
    the file's bytes are hashed before and after the read, and a file that is not the
    one the fingerprint holds (rewritten, replaced, removed, or new) fails the job: every
    shard of a run draws from exactly the motions its fingerprint names."""
    if digests is None:
        return read_motion(path)
    want = digests.get(path)
    if want is None:
        raise JobError(f"{path}: changed while the job ran (it is not among the motion files this run's "
                       "fingerprint holds); run into a new -o")
    _unchanged(path, want)
    try:
        return read_motion(path)
    finally:  # a read that failed because the file was being rewritten fails the job too
        _unchanged(path, want)


def _motion_bank(files, chosen, joint_names, digests=None):
    """The frames of motion files `chosen` (pose F×3K, Y-up) and their pelvis heights
    (STAND_HEIGHT: motion files' own heights are of another world). With `digests`,
    each file read is checked to be the one the fingerprint holds (JobError if not)."""
    poses = []
    for i in chosen:
        try:
            pose = pose_for_model(_read_motion_as_fingerprinted(files[i], digests).pose, joint_names)
            if not len(pose):
                raise ValueError("it holds no frames")
        except JobError:
            raise
        except (ValueError, OSError) as e:  # MotionError too: a file that cannot be read or mapped
            # gives no frames, named once; the choice of files stays the same
            if files[i] not in _warned:
                _warned.add(files[i])
                log.warning("synth: skipped motion file %s: %s", files[i], os_reason(e).removeprefix(files[i] + ": "))
            continue
        root = rodrigues(pose[:, :3].reshape(-1, 3))
        up = root[:, :, 1].mean(axis=0)  # where the body's up axis points in the world
        if up[2] > up[1]:  # a Z-up world (AMASS): turn it Y-up
            pose = pose.copy()
            pose[:, :3] = axis_angle_from_matrix(_Z_UP_TO_Y_UP @ root)
        poses.append(pose)
    if not poses:
        raise ValueError(f"no usable motion file among the {len(chosen)} drawn for this shard "
                         "(each one skipped is named above)")
    pose = np.concatenate(poses)
    return pose, np.full(len(pose), STAND_HEIGHT)


class _Shards:
    """Computes shards: one engine per topology holding the mix's models of it (female
    and male of a family pose in one launch, each body indexing its model) and one
    device sampler per engine; every number of a sample drawn from the counter-based
    generator by its global index."""

    def __init__(self, s: SynthSettings, library: ModelLibrary):
        self.s, self.library = s, library
        self.engines, self.samplers = {}, {}
        self.genders = gender_codes(s, library)
        self.bank = None if s.motion else procedural_bank(s.seed)
        self.files = [real for real, _, _ in _motion_files(s.motion)] if s.motion else None
        if self.files is not None and not self.files:
            raise ValueError(f"--motion {s.motion!r} holds no motion files")
        self._motion = (None, None)  # (shard, its frames), read once for every engine
        self.digests = None  # real path -> SHA-256 of the run's fingerprint (SynthJob.work sets it)

    def engine(self, key):
        """(engine key, the Engine of model `key`'s topology, `key`'s index in it)."""
        return topology_engine(self.engines, self.library, key, self.s)

    def _sampler(self, key, shard):
        """The sampler on engine `key`, holding the bank that shard `shard` draws from
        (procedural: one bank for every shard, uploaded once)."""
        eng = self.engines[key]
        if key not in self.samplers:
            self.samplers[key] = [sampler(eng, self.s.seed, self.s.image_size), None]
        entry = self.samplers[key]
        bank_key = "procedural" if self.files is None else shard
        if entry[1] != bank_key:
            names = eng.model.joint_names  # one topology: its models' joints are one list
            if self.files is None:
                entry[0].set_bank(pose_for_model(self.bank[0], names), self.bank[1][:, 1])
            else:
                if self._motion[0] != shard:
                    chosen = shard_files(self.s.seed, shard, len(self.files), self.s.files_per_shard)
                    self._motion = shard, _motion_bank(self.files, chosen, names, self.digests)
                entry[0].set_bank(*self._motion[1])
            entry[1] = bank_key
        return entry[0]

    def make(self, index: int) -> dict:
        s = self.s
        n = min(s.shard_size, s.count - index * s.shard_size)
        first = index * s.shard_size
        codes = genders(s.seed, first + np.arange(n), self.genders)
        out = {"gender": codes.astype(np.uint8)}  # an index into the settings' gender table
        chosen = {int(c): self.library.choose(self.genders[c], "smpl") for c in np.unique(codes)}
        # stored as wide as drawn for the widest model
        stored = {"betas": max(s.components(c.model)[0] for c in chosen.values()),
                  "expression": max(s.components(c.model)[1] for c in chosen.values())}
        groups = {}  # engine key -> the gender codes it poses
        model_of = np.zeros(len(self.genders), np.int32)  # per gender code: its model in its engine
        width_of = {name: np.zeros(len(self.genders), np.int64) for name in stored}  # and that model's components
        for code, c in chosen.items():
            key, _, model_of[code] = self.engine(c.key)
            width_of["betas"][code], width_of["expression"][code] = c.model.n_betas, c.model.n_expressions
            groups.setdefault(key, []).append(code)
        for key, members in groups.items():
            smp, eng = self._sampler(key, index), self.engines[key]
            rows = np.nonzero(np.isin(codes, members))[0].astype(np.int32)
            step = self._batch_size(smp, eng)
            for lo in range(0, len(rows), step):
                r = rows[lo:lo + step]
                for name, a in self._batch(smp, eng, first, r, model_of[codes[r]]).items():
                    if name not in out:
                        width = (stored[name],) if name in stored else a.shape[1:]
                        out[name] = np.zeros((n, *width), a.dtype)
                    if name in stored:  # a model's components beyond its own stay 0
                        widths = width_of[name][codes[r]]
                        a = np.where(np.arange(a.shape[1]) < widths[:, None], a, 0).astype(a.dtype)
                        out[name][r] = a[:, :stored[name]]  # the engine may hold a wider model not drawn
                    else:
                        out[name][r] = a
        return out

    def _skins(self, smp, eng) -> bool:
        """Whether batches go through forward (skinned meshes) rather than
        forward_kinematics: meshes stored, or boxes the sampler cannot find from the
        transforms alone (mesh_boxes: OpenCL, models without pose blend shapes)."""
        want = set(self.s.outputs)
        # mesh_boxes blends all the model's shape components and no expression
        boxes_alone = getattr(smp, "boxes_from_transforms", False) and self.s.components(eng.model) == (
            eng.model.n_betas, 0)
        return bool(want & {"vertices", "vertices2d"}) or ("bbox" in want and not boxes_alone)

    def _batch_size(self, smp, eng) -> int:
        """--batch, or on a CPU with meshes skinned, as many bodies as fit their vertices
        in CPU_VERTEX_BYTES: they are projected while still in the cache (the free body's
        bbox path through forward ran 1.2-1.6x faster so, 52 bodies a batch, than with
        4096 on the 2-core Xeon; mesh_boxes keeps no mesh and wants big batches)."""
        if not self._skins(smp, eng) or eng.device_info["type"] != "cpu":
            return self.s.batch
        return max(1, min(self.s.batch, CPU_VERTEX_BYTES // (12 * eng.model.n_verts)))

    def _batch(self, smp, eng, first, rows, model) -> dict:
        """One batch of a shard's rows on the device (`model`: each row's model in the
        engine); only the stored arrays come back. Betas are drawn as wide as the
        engine's widest model: a narrower model's extra components meet zero blend
        shapes, and the generator draws each component alike at any width. Expression
        components are the draws after the engine's shape components (n_betas + e), so
        --betas does not change them."""
        want = set(self.s.outputs)
        skin = self._skins(smp, eng)
        n_shape, n_expression = self.s.components(eng.model)
        pose, drawn, trans = smp.sample(first, rows, eng.model.n_betas + n_expression if n_expression else n_shape)
        betas, expression = drawn, None
        if n_expression:
            start = eng.model.n_betas
            betas = drawn[:, :n_shape] if n_shape else None
            expression = drawn[:, start:start + n_expression]
        run = eng.forward if skin else eng.forward_kinematics
        res = run(pose, betas, trans, model=model if len(eng.models) > 1 else None, check_inputs=False,
                  out=smp.outputs(len(rows), skin), expression=expression)
        cameras, joints2d, boxes = smp.cameras(first, rows, res.joints)
        vertices2d = None
        if "bbox" in want and not skin:
            smp.mesh_boxes(betas, res.transforms, trans, cameras, boxes)
        elif want & {"bbox", "vertices2d"}:
            vertices2d = smp.project_vertices(res.vertices, cameras, boxes,
                                              self.s.dtype if "vertices2d" in want else None)
        f32 = lambda a: smp.to_numpy(a).astype(np.float32, copy=False)  # noqa: E731
        drawn = f32(drawn)  # views of it are not read back: the whole, cut on the host
        part = {"betas": drawn[:, :n_shape], "pose": f32(pose), "trans": f32(trans),
                **split_cameras(smp.to_numpy(cameras))}
        if n_expression:
            part["expression"] = drawn[:, eng.model.n_betas:eng.model.n_betas + n_expression]
        if "joints" in want:
            part["joints"] = f32(res.joints)
        if "joints2d" in want:
            part["joints2d"] = f32(joints2d)
        if "bbox" in want:  # of the whole projected mesh, not of its joints
            part["bbox"] = smp.boxes_to_numpy(boxes).astype(np.float32, copy=False)
        if "vertices" in want:
            part["vertices"] = f32(res.vertices).astype(self.s.dtype)
        if "vertices2d" in want:  # pixels: float16 is within 0.25 px below 1024
            part["vertices2d"] = smp.to_numpy(vertices2d)
        return part


def gender_codes(s: SynthSettings, library) -> tuple:
    """The table a shard's gender codes index: the mix of a model folder, else neutral."""
    return tuple(s.genders) if library.files else ("neutral",)


@dataclass
class SynthSummary(JobSummary):
    """Of a synth job: a unit is a shard."""

    written: int = 0  # shards this run
    samples: int = 0  # samples this run

    def merge(self, other: "SynthSummary") -> None:
        super().merge(other)
        self.written += other.written
        self.samples += other.samples

    def report(self, outdir) -> str:
        lines = [f"{self.samples} samples in {self.written} shards under {outdir} ({self.seconds:.1f} s); "
                 f"{self.skipped} shards already complete, {self.elsewhere} done by another job, "
                 f"{len(self.failures)} failed"]
        return "\n".join(lines + [f"  FAILED {name}: {reason}" for name, reason in self.failures])


def _settings_record(manifest, s, fp, outdir, gender_table):
    """The first record of a dataset: its settings and gender code table; a rerun must
    match them."""
    if os.path.exists(os.path.join(outdir, SYNTH_FORMAT_1_NAME)):
        raise JobError(f"{outdir} holds a dataset of synth format version 1 ({SYNTH_FORMAT_1_NAME}); this "
                         f"version writes format {FORMAT_VERSION} with other sampling: choose a new -o")
    # of two jobs started at once on a new folder, the second sees the first's settings
    have = manifest.append_once("settings", state="settings", version=FORMAT_VERSION, count=s.count, seed=s.seed,
                                shard_size=s.shard_size, fingerprint=fp, gender_codes=list(gender_table),
                                settings={k: v for k, v in s.recorded().items() if k not in ("progress",)})
    if have.get("version") != FORMAT_VERSION:
        raise JobError(f"{outdir} holds a dataset of synth format version {have.get('version')}; this "
                         f"version writes format {FORMAT_VERSION} with other sampling and shard layout: "
                         "it cannot be resumed, choose a new -o")
    elif have.get("fingerprint") != fp or have.get("count") != s.count:
        raise JobError(f"{outdir} holds a dataset made with other settings (or another backend, "
                         "device, version or build of the kernels); choose a new -o")


def save_npz(f, arrays: dict) -> None:
    """np.savez's bytes (stored members, zip64, each array in .npy format), with the zip
    closed on the way out of an error: NumPy 1.24 left it open on a failed write, and its
    __del__ later printed a traceback into the job's one-line disk-full message."""
    with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as z:
        for name, value in arrays.items():
            with z.open(name + ".npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def store_shard(arrays: dict, unit, ledger) -> dict:
    """Write shard `unit` through the one commit path (jobs.commit); returns its done
    record, or {"error": reason} for a write error of this shard or a file at its path
    that is not the project's (left alone). A full disk stops the job (JobError). Safe
    on several threads at once (one shard each)."""
    def holds_same():
        buf = io.BytesIO()
        save_npz(buf, arrays)
        return holds_bytes(unit.out, buf.getvalue())

    try:
        return commit(ledger, unit.rel, unit.out,
                      lambda: atomic_write(unit.out, lambda f: save_npz(f, arrays), ledger.job_id), holds_same,
                      lambda: {"settings": ledger.fp, "samples": int(len(arrays["gender"])),
                               "sha256": file_hash(unit.out), "size": os.path.getsize(unit.out)},
                      mark_writing=False)
    except ValueError as e:
        return {"error": str(e)}
    except OSError as e:
        if is_disk_full(e):
            raise JobError(disk_full_message(ledger.outdir, e)) from None
        return {"error": e.strerror or str(e)}


class WriterPool:
    """Shards written by `threads` threads while the caller computes the next: at most
    `threads` shards wait or are written at once (memory stays bounded); `finished`
    runs on the caller's thread, in `submit` and `drain`."""

    def __init__(self, threads: int, finished):
        self.threads, self.finished = threads, finished
        self.pool = ThreadPoolExecutor(threads, thread_name_prefix="smplgpu-shard-writer")
        self.pending = []

    def submit(self, unit, write) -> None:
        while len(self.pending) >= self.threads:
            self._finish_one()
        self.pending.append((unit, self.pool.submit(write)))

    def _finish_one(self):
        done, _ = wait([f for _, f in self.pending], return_when=FIRST_COMPLETED)
        for item in [p for p in self.pending if p[1] in done]:
            self.pending.remove(item)
            self.finished(item[0], item[1].result())

    def drain(self) -> None:
        while self.pending:
            self._finish_one()

    def close(self) -> None:
        """Wait for the writes under way (a failure elsewhere leaves no thread writing)."""
        self.pool.shutdown(wait=True)


# Shards handed to a worker of a distributed run at once: several, so that the worker
# writes one while it makes the next (one shard a call left its device idle while it
# wrote: half the local rate on an H100).
SHARDS_PER_CALL = 8


class SynthJob(JobKind):
    """`smplgpu synth` as a kind of job (see JobKind): a unit is a shard, made from the
    settings alone; `shards`: the indices to do (None: all)."""

    name = "synth"
    reads_inputs = False
    marks_writing = False
    progress_unit = "sample"
    motion_digests = None  # of --motion's files, as the fingerprint holds them (begin)

    def __init__(self, settings: SynthSettings, shards=None, verify: bool = False):
        super().__init__(settings, verify=verify)
        self.shards = shards

    def discover(self) -> list:
        s = self.settings
        n_shards = -(-s.count // s.shard_size)
        indices = list(range(n_shards) if self.shards is None else self.shards)
        bad = [i for i in indices if not (isinstance(i, (int, np.integer)) and 0 <= i < n_shards)]
        if bad:
            raise JobError(f"shards must be indices in [0, {n_shards}), got {bad[:5]}")
        return [(None, None, shard_name(i)) for i in indices]

    def output_name(self, rel: str) -> str:
        return rel

    def count_frames(self, path: str) -> None:
        return None  # a shard's size and hash are checked

    def prepare(self, library) -> _Shards:
        return _Shards(self.settings, library)

    def identity_engine(self, state: _Shards):
        return state.engine(state.library.choose("neutral", "smpl").key)[1]

    def begin(self, plan, fp: str) -> None:
        for gender in gender_codes(self.settings, plan.library):
            choice = plan.library.choose(gender, "smpl")
            self.settings.check_model(choice.key, choice.model)
        _settings_record(plan.manifest, self.settings, fp, plan.outdir, gender_codes(self.settings, plan.library))
        if self.settings.motion:  # those of the output_settings call that made `fp`, sent to the workers
            self.motion_digests = getattr(self.settings, "_motion_digests", None)

    def progress(self, unit) -> int:
        s = self.settings
        return min(s.shard_size, s.count - shard_index(unit.rel) * s.shard_size)

    def chunk_size(self) -> int:
        return SHARDS_PER_CALL * self.settings.shard_size

    def new_summary(self) -> SynthSummary:
        return SynthSummary()

    def worker_key(self):
        return dataclasses.astuple(dataclasses.replace(self.settings, outdir="", count=0))

    def work(self, units, ledger, maker, bar, summary) -> dict:
        """Each shard made on this thread and handed to the writer threads, which store it
        while the next is made."""
        def finished(unit, record):
            if "error" in record:
                summary.failures.append((unit.rel, record["error"]))
            else:
                summary.written += 1
                summary.samples += record["samples"]
                bar.update(record["samples"])
            ledger.release(unit)

        digests = self.motion_digests
        if digests is not None and list(maker.files) != list(digests):
            raise JobError(f"--motion {self.settings.motion}: its motion files changed while the job ran "
                           "(files added or removed); run into a new -o")
        maker.digests = digests
        writers = WriterPool(self.settings.writers, finished)
        try:
            for unit in units:
                if ledger.take(unit):
                    arrays = maker.make(shard_index(unit.rel))
                    writers.submit(unit, lambda u=unit, a=arrays: store_shard(a, u, ledger))
            writers.drain()
        finally:
            writers.close()
        return {}


def run_synth(s: SynthSettings, shards=None, verify: bool = False) -> SynthSummary:
    """Write the dataset (or only the shard indices in `shards`, for splitting a run
    across jobs and machines: jobs may share one folder, each shard is claimed by one);
    returns the summary. With `verify`, finished shards are hashed again. With `s.ray`
    or `s.devices`, shards are computed on workers (jobs.distributed)."""
    return run_job(SynthJob(s, shards, verify))
