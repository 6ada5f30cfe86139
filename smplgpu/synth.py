"""`smplgpu synth`: synthetic human datasets (SURREAL/BEDLAM style) as shards of plain
NumPy arrays plus a manifest. Shard i depends only on (seed, i, settings): a run killed
and rerun, or split across machines, gives byte-identical shards."""
from __future__ import annotations

import hashlib
import io
import logging
import os
import time
from dataclasses import asdict, dataclass

import numpy as np

from .cache_job import find_motion_files, until_done
from .engine import Engine
from .fingerprint import compute_identity, digest
from .jobfiles import JobLock, atomic_write, file_hash, free_bytes, is_disk_full, prepare_output_folder
from .library import ModelLibrary
from .manifest import Manifest
from .motion import MotionError, is_shape_only_name, pose_for_model, read_motion
from .procedural import MOTIONS, STAND_HEIGHT, generate
from .rotations import axis_angle_from_matrix, rodrigues

OUTPUTS = ("joints", "joints2d", "bbox", "vertices", "vertices2d")
log = logging.getLogger("smplgpu")
FORMAT_VERSION = 2  # of sampling and shard layout: a folder of another version is refused


@dataclass
class SynthSettings:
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
    devices: tuple = ()  # several devices of this host, a worker process each

    def fingerprint(self, library, identity: dict) -> str:
        """What shard contents depend on (not where or how fast they are computed), the
        backend that computes them included: shards of equal fingerprints are
        byte-identical, so a resumed or split run never mixes backends."""
        keep = {k: v for k, v in asdict(self).items()
                if k not in ("outdir", "count", "backend", "device", "batch", "progress", "ray", "devices")}
        keep["model"] = library.fingerprint()
        keep["version"] = FORMAT_VERSION
        keep["compute"] = identity
        if self.motion:
            keep["motion_files"] = [(rel, os.path.getsize(real)) for real, _, rel in _motion_files(self.motion)]
        return digest(keep)


def _motion_files(folder):
    return [f for f in find_motion_files([folder]) if not is_shape_only_name(os.path.basename(f[0]))]


MAX_IMAGE_SIZE = 1 << 16
MAX_SHARD_SIZE = 1 << 20
MAX_SHARDS = 10_000_000


def _check(s: SynthSettings):
    if not 1 <= s.shard_size <= MAX_SHARD_SIZE:
        raise ValueError(f"--shard-size must be between 1 and {MAX_SHARD_SIZE}, got {s.shard_size}")
    if not 1 <= s.count <= MAX_SHARDS * s.shard_size:
        raise ValueError(f"--count must be between 1 and {MAX_SHARDS} shards of --shard-size "
                         f"({MAX_SHARDS * s.shard_size}), got {s.count}")
    if not 0 <= s.seed < 2**63:
        raise ValueError(f"--seed must be an integer in [0, 2**63), got {s.seed}")
    if not 1 <= s.batch <= MAX_SHARD_SIZE:
        raise ValueError(f"--batch must be between 1 and {MAX_SHARD_SIZE}, got {s.batch}")
    width, height = s.image_size
    if not (1 <= width <= MAX_IMAGE_SIZE and 1 <= height <= MAX_IMAGE_SIZE):
        raise ValueError(f"--width and --height must be between 1 and {MAX_IMAGE_SIZE} pixels, "
                         f"got {width} and {height}")
    bad = [o for o in s.outputs if o not in OUTPUTS]
    if bad:
        raise ValueError(f"--outputs must be among {OUTPUTS}, got {bad}")
    if s.dtype not in ("float16", "float32"):
        raise ValueError(f"--dtype must be float16 or float32, got {s.dtype!r}")
    if s.devices and s.device:
        raise ValueError(f"--devices and --device exclude each other, got --device {s.device}")
    if s.motion and not os.path.isdir(s.motion):
        raise ValueError(f"--motion must be a folder of motion files, got {s.motion!r}")


# --- sampling ---------------------------------------------------------------------------

def procedural_bank(seed: int, fps: float = 30.0, seconds: float = 4.0, per_kind: int = 6):
    """Frames of every procedural motion with several variations: (pose F×72, trans F×3)."""
    seqs = [generate(kind, seconds, fps, seed=seed * 1000 + k) for kind in MOTIONS for k in range(per_kind)]
    return np.concatenate([s.pose for s in seqs]), np.concatenate([s.trans for s in seqs])


_Z_UP_TO_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # -90° about X


_warned: set = set()


def _motion_frames(rng, files, n, joint_names, count):
    """n (pose, trans) frames drawn from `count` random motion files."""
    chosen = rng.choice(len(files), size=min(count, len(files)), replace=False)
    poses, trans = [], []
    for i in sorted(chosen):
        try:
            seq = read_motion(files[i])
        except MotionError as e:  # a bad file gives no frames; the choice of files stays the same
            if files[i] not in _warned:
                _warned.add(files[i])
                log.warning("synth: skipped motion file %s", e)
            continue
        pose = pose_for_model(seq.pose, joint_names)
        root = rodrigues(pose[:, :3].reshape(-1, 3))
        up = root[:, :, 1].mean(axis=0)  # where the body's up axis points in the world
        if up[2] > up[1]:  # a Z-up world (AMASS): turn it Y-up
            pose = pose.copy()
            pose[:, :3] = axis_angle_from_matrix(_Z_UP_TO_Y_UP @ root)
        poses.append(pose)
        trans.append(seq.trans)
    if not poses:
        raise ValueError("no readable motion file among those drawn for this shard")
    pose, tr = np.concatenate(poses), np.concatenate(trans)
    pick = rng.integers(0, len(pose), n)
    return pose[pick], tr[pick]


def sample_cameras(rng, joints, image_size):
    """Intrinsics and extrinsics (OpenCV: x right, y down, z forward) that keep each
    body in view: a random direction around it, a random focal length and a distance
    that makes the body fill 40-85% of the image."""
    n = len(joints)
    width, height = image_size
    focal = rng.uniform(0.8, 1.8, n) * max(width, height)
    cam_K = np.zeros((n, 3, 3))
    cam_K[:, 0, 0] = cam_K[:, 1, 1] = focal
    cam_K[:, 0, 2] = width / 2 + rng.uniform(-0.02, 0.02, n) * width
    cam_K[:, 1, 2] = height / 2 + rng.uniform(-0.02, 0.02, n) * height
    cam_K[:, 2, 2] = 1
    center = 0.5 * (joints.min(axis=1) + joints.max(axis=1))
    radius = np.linalg.norm(joints - center[:, None], axis=2).max(axis=1) + 0.25  # flesh beyond joints
    fill = rng.uniform(0.4, 0.85, n)
    distance = focal * radius / (0.5 * min(width, height) * fill)
    azimuth = rng.uniform(-np.pi, np.pi, n)
    elevation = rng.uniform(np.radians(-10), np.radians(35), n)
    eye = center + distance[:, None] * np.stack(
        [np.sin(azimuth) * np.cos(elevation), np.sin(elevation), np.cos(azimuth) * np.cos(elevation)], axis=1)
    forward = center + rng.normal(0, 0.05, (n, 3)) - eye
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    cam_R = np.stack([right, down, forward], axis=1)  # rows: camera axes in world
    cam_t = -np.einsum("nij,nj->ni", cam_R, eye)
    return cam_K, cam_R, cam_t


def _projected_planes(points, cam_K, cam_R, cam_t, chunk=128):
    """Yields (bodies slice, u, v): pixel coordinates of n×P×3 world points under
    K (R x + t) / depth, in float32 chunks, one coordinate plane at a time (NumPy's
    fast paths; a B×P×3×3 product would be ten times slower)."""
    m = np.einsum("nij,njk->nik", cam_K, cam_R).astype(np.float32)  # K R
    c = np.einsum("nij,nj->ni", cam_K, cam_t).astype(np.float32)  # K t
    for lo in range(0, len(points), chunk):
        sl = slice(lo, lo + chunk)
        x, y, z = (np.ascontiguousarray(points[sl, :, i], dtype=np.float32) for i in range(3))
        row = lambda r: x * m[sl, r, 0, None] + y * m[sl, r, 1, None] + z * m[sl, r, 2, None] + c[sl, r, None]  # noqa: E731
        inv_depth = 1.0 / row(2)
        yield sl, row(0) * inv_depth, row(1) * inv_depth


def project(points, cam_K, cam_R, cam_t):
    """n×P×3 world points to n×P×2 pixels."""
    out = np.empty(points.shape[:2] + (2,), np.float32)
    for sl, u, v in _projected_planes(points, cam_K, cam_R, cam_t):
        out[sl, :, 0], out[sl, :, 1] = u, v
    return out


def projected_bbox(points, cam_K, cam_R, cam_t):
    """n×4 pixel boxes (x_min, y_min, x_max, y_max) of n×P×3 world points."""
    out = np.empty((len(points), 4), np.float32)
    for sl, u, v in _projected_planes(points, cam_K, cam_R, cam_t):
        out[sl] = np.stack([u.min(axis=1), v.min(axis=1), u.max(axis=1), v.max(axis=1)], axis=1)
    return out


class _Shards:
    """Computes shards: one engine per model, inputs sampled per shard from its own RNG."""

    def __init__(self, s: SynthSettings, library: ModelLibrary):
        self.s, self.library = s, library
        self.engines = {}
        self.bank = None if s.motion else procedural_bank(s.seed)
        self.files = [real for real, _, _ in _motion_files(s.motion)] if s.motion else None
        if self.files is not None and not self.files:
            raise ValueError(f"--motion {s.motion!r} holds no motion files")

    def engine(self, key, model):
        if key not in self.engines:
            self.engines[key] = Engine(model, backend=self.s.backend, device=self.s.device,
                                       precision=self.s.precision)
        return self.engines[key]

    def make(self, index: int) -> dict:
        s = self.s
        n = min(s.shard_size, s.count - index * s.shard_size)
        rng = np.random.default_rng([s.seed, index])
        genders = rng.choice(s.genders, n) if self.library.files else np.full(n, "neutral")
        chosen = {g: (c.key, c.model) for g in sorted(set(genders)) for c in [self.library.choose(g, "smpl")]}
        out = {"index": np.arange(index * s.shard_size, index * s.shard_size + n),
               "gender": genders.astype("<U7")}
        first_model = next(iter(chosen.values()))[1]
        k = first_model.n_joints
        if self.bank is not None:
            pick = rng.integers(0, len(self.bank[0]), n)
            pose = pose_for_model(self.bank[0][pick], first_model.joint_names)
            base_trans = self.bank[1][pick]
        else:
            pose, base_trans = _motion_frames(rng, self.files, n, first_model.joint_names, s.files_per_shard)
        # random global rotation about the vertical, random placement on the ground
        yaw = rng.uniform(-np.pi, np.pi, n)
        root = np.einsum("nij,njk->nik", rodrigues(np.stack([np.zeros(n), yaw, np.zeros(n)], 1)),
                         rodrigues(pose[:, :3]))
        pose = pose.copy()
        pose[:, :3] = axis_angle_from_matrix(root)
        trans = np.column_stack([rng.uniform(-2, 2, n), base_trans[:, 1] if self.bank is not None
                                 else np.full(n, STAND_HEIGHT), rng.uniform(-2, 2, n)])
        betas = np.zeros((n, max(m.n_betas for _, m in chosen.values())), np.float32)
        joints = np.zeros((n, k, 3), np.float32)
        want_vertices = {"vertices", "vertices2d"} & set(s.outputs) or "bbox" in s.outputs
        vertices = None
        for g, (key, model) in chosen.items():
            rows = np.nonzero(genders == g)[0]
            b = rng.normal(0, 1, (len(rows), model.n_betas)).astype(np.float32)
            betas[rows, :model.n_betas] = b
            eng = self.engine(key, model)
            for lo in range(0, len(rows), s.batch):
                r = rows[lo:lo + s.batch]
                args = (pose[r].astype(np.float32), betas[r, :model.n_betas], trans[r].astype(np.float32))
                res = eng.forward(*args) if want_vertices else eng.forward_kinematics(*args)
                joints[r] = res.joints
                if want_vertices:
                    if vertices is None:
                        vertices = np.zeros((n, model.n_verts, 3), np.float32)
                    vertices[r] = res.vertices
        cam_K, cam_R, cam_t = sample_cameras(rng, joints.astype(np.float64), s.image_size)
        out.update(betas=betas, pose=pose.astype(np.float32), trans=trans.astype(np.float32),
                   cam_K=cam_K.astype(np.float32), cam_R=cam_R.astype(np.float32),
                   cam_t=cam_t.astype(np.float32))
        if "joints" in s.outputs:
            out["joints"] = joints
        if "joints2d" in s.outputs:
            out["joints2d"] = project(joints, cam_K, cam_R, cam_t)
        if "bbox" in s.outputs:  # of the whole body, not of its joints
            out["bbox"] = projected_bbox(vertices, cam_K, cam_R, cam_t)
        if "vertices" in s.outputs:
            out["vertices"] = vertices.astype(s.dtype)
        if "vertices2d" in s.outputs:  # pixels: float16 is within 0.25 px below 1024
            out["vertices2d"] = project(vertices, cam_K, cam_R, cam_t).astype(s.dtype)
        return out


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


@dataclass
class SynthSummary:
    written: int = 0  # shards this run
    samples: int = 0  # samples this run
    skipped: int = 0  # shards complete from an earlier run
    elsewhere: int = 0  # shards claimed by another job sharing the folder
    failures: list = None  # (shard, reason)
    seconds: float = 0.0

    def report(self, outdir) -> str:
        lines = [f"{self.samples} samples in {self.written} shards under {outdir} ({self.seconds:.1f} s); "
                 f"{self.skipped} shards already complete, {self.elsewhere} done by another job, "
                 f"{len(self.failures)} failed"]
        return "\n".join(lines + [f"  FAILED {name}: {reason}" for name, reason in self.failures])


def _shard_done(outdir, entry, fp, verify) -> bool:
    if not entry or entry.get("state") != "done" or entry.get("settings") != fp:
        return False
    path = os.path.join(outdir, entry["unit"])
    try:
        if os.path.getsize(path) != entry.get("size"):
            return False
        return not verify or file_hash(path) == entry.get("sha256")
    except OSError:
        return False


def _settings_record(manifest, s, fp, outdir):
    """The first record of a dataset: its settings; a rerun must match them."""
    if os.path.exists(os.path.join(outdir, "manifest.json")):
        raise ValueError(f"{outdir} holds a dataset of synth format version 1 (manifest.json); this "
                         f"version writes format {FORMAT_VERSION} with other sampling: choose a new -o")
    have = manifest.get("settings")
    if have is None:
        manifest.append("settings", state="settings", version=FORMAT_VERSION, count=s.count, seed=s.seed,
                        shard_size=s.shard_size, fingerprint=fp,
                        settings={k: v for k, v in asdict(s).items() if k not in ("progress",)})
    elif have.get("fingerprint") != fp or have.get("count") != s.count:
        raise ValueError(f"{outdir} holds a dataset made with other settings (or another backend, "
                         "device or version); choose a new -o")


def write_shard(maker: "_Shards", outdir: str, index: int, job_id: str, may_replace: bool) -> dict:
    """Compute shard `index` and write it atomically; returns its manifest record. A file
    at its path that the manifest does not record is kept if it holds exactly this shard,
    and is otherwise left alone (the shard fails). A full disk stops the job
    (ValueError); another write error is returned as the shard's failure ({"error": ...})."""
    arrays = maker.make(index)
    target = os.path.join(outdir, shard_name(index))
    if os.path.lexists(target) and not may_replace:
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        if not os.path.isfile(target) or os.path.islink(target) or file_hash(target) != \
                hashlib.sha256(buf.getvalue()).hexdigest():
            return {"error": f"{target} exists and was not written by smplgpu: it is not replaced"}
    try:
        atomic_write(target, lambda f: np.savez(f, **arrays), job_id)
    except OSError as e:
        if is_disk_full(e):
            raise ValueError(f"disk full writing {target}: {free_bytes(outdir) / 2**20:.0f} MiB "
                             "free; a rerun finishes the rest") from None
        return {"error": e.strerror or str(e)}
    return {"state": "done", "samples": int(len(arrays["index"])), "sha256": file_hash(target),
            "size": os.path.getsize(target)}


def run_synth(s: SynthSettings, shards=None, verify: bool = False) -> SynthSummary:
    """Write the dataset (or only the shard indices in `shards`, for splitting a run
    across jobs and machines: jobs may share one folder, each shard is claimed by one);
    returns the summary. With `verify`, finished shards are hashed again. With `s.ray`
    or `s.devices`, shards are computed on workers (smplgpu.distributed)."""
    from tqdm import tqdm

    _check(s)
    library = ModelLibrary(s.model)
    outdir = prepare_output_folder(s.outdir)
    n_shards = -(-s.count // s.shard_size)
    indices = list(range(n_shards) if shards is None else shards)
    bad = [i for i in indices if not (isinstance(i, (int, np.integer)) and 0 <= i < n_shards)]
    if bad:
        raise ValueError(f"shards must be indices in [0, {n_shards}), got {bad[:5]}")
    first = library.choose("neutral", "smpl")
    pool = maker = None
    if s.ray or s.devices:
        from .distributed import start_pool
        pool = start_pool(s.ray, s.devices, s.backend)
        identity = pool.identity(s, first)
    else:
        maker = _Shards(s, library)
        identity = compute_identity(maker.engine(first.key, first.model))
    fp = s.fingerprint(library, identity)
    summary = SynthSummary(failures=[])
    t0 = time.perf_counter()
    try:
        with JobLock(outdir) as lock:
            manifest = Manifest(outdir, "synth")
            try:
                _settings_record(manifest, s, fp, outdir)
                lock.remove_dead_temporaries()
                todo = []
                for i in indices:
                    if _shard_done(outdir, manifest.get(shard_name(i)), fp, verify):
                        summary.skipped += 1
                    else:
                        todo.append(i)
                bar = tqdm(total=sum(min(s.shard_size, s.count - i * s.shard_size) for i in todo), unit="sample",
                           unit_scale=True, desc="synth", disable=None if s.progress else True, dynamic_ncols=True)

                busy = []

                def claim(i):
                    name = shard_name(i)
                    if not lock.claim(name):
                        busy.append(i)  # another live job has it: tried again after the rest
                        return False
                    manifest.refresh()
                    if _shard_done(outdir, manifest.get(name), fp, verify):
                        lock.release(name)
                        summary.elsewhere += 1
                        return False
                    return True

                def finished(i, record):
                    name = shard_name(i)
                    if "error" in record:
                        summary.failures.append((name, record["error"]))
                    else:
                        manifest.append(name, settings=fp, **record)
                        summary.written += 1
                        summary.samples += record["samples"]
                        bar.update(record["samples"])
                    lock.release(name)

                def may_replace(i):
                    return manifest.get(shard_name(i)) is not None

                def run(indices):
                    if pool is not None:
                        pool.run_synth(s, outdir, lock.id, indices, claim, may_replace, finished)
                    else:
                        for i in indices:
                            if claim(i):
                                finished(i, write_shard(maker, outdir, i, lock.id, may_replace(i)))
                    return {}

                until_done(todo, run, lambda: busy)
                bar.close()
            finally:
                manifest.close()
    finally:
        if pool is not None:
            pool.close()
    summary.seconds = time.perf_counter() - t0
    return summary
