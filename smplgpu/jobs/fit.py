"""`smplgpu fit`: vertex caches (NPY, PC2, MDD, USD, folders of OBJ/PLY frames) back to
AMASS-style `.npz` (poses, trans, betas, gender, mocap_framerate) that `smplgpu cache`
reads, one per sequence, mirroring the input tree. The same job shape and guarantees as
`cache` (plan, locks, manifest, resume, one failure policy); a sequence gets one body
(betas shared over its frames)."""
from __future__ import annotations

import hashlib
import io
import os
import time
from dataclasses import dataclass

import numpy as np

from ..core.atomic import atomic_write, holds_bytes, is_disk_full
from ..core.families import type_of
from ..fitting.fitter import BACKENDS as FIT_BACKENDS
from ..fitting.fitter import fit, resolve_backend
from ..formats.motion import FPS_RANGE, fps_in_range
from ..formats.readers import MESH_EXTENSIONS, READERS, read_cache
from ..formats.writers import is_reserved_name
from .cache import CacheSummary, InputFailed, JobError, LocalLedger, _Plan, disk_full_message, until_done
from .files import find_files
from .fingerprint import digest
from .library import _gender_from_name

MAX_COORDINATE = 1e5  # metres: caches beyond this are not bodies in metres, and float32 fits overflow


@dataclass
class FitSettings:
    outdir: str
    model: str = "default"
    fps: float = 30.0  # of inputs whose format stores none (NPY, PC2, OBJ/PLY)
    iterations: int = 4
    backend: str = "auto"
    device: str | None = None
    up: str = "z"  # the up axis the caches' coordinates use, written as `up_axis`
    strict: bool = False
    progress: bool = True
    verify: bool = False


def find_caches(specs):
    """(real path, real root, rel) of each cache; a folder of OBJ/PLY frames is one input."""
    found, folders = [], {}
    def accept(name):  # caches, not the topology files written beside point caches
        return name.lower().endswith(tuple(READERS) + MESH_EXTENSIONS) and not is_reserved_name(name)

    for real, root, rel in find_files(specs, accept):
        if real.lower().endswith(MESH_EXTENSIONS):
            folders.setdefault(os.path.dirname(real), (root, os.path.dirname(rel)))
        else:
            found.append((real, root, rel))
    for folder, (root, rel) in folders.items():
        if rel in ("", "."):
            raise JobError(f"{folder}: OBJ/PLY frames must sit in a folder of their own under the input root")
        found.append((folder, root, rel.removesuffix(".obj.d").removesuffix(".ply.d")))
    return sorted(found)


def _fit_output_rel(rel):
    """a/walk.pc2 -> a/walk.npz; a folder of frames a/walk (from a/walk.obj.d) -> a/walk.npz."""
    stem, ext = os.path.splitext(rel)
    return (stem if ext.lower() in READERS else rel) + ".npz"


def _npz_frames(path):
    with np.load(path, allow_pickle=False) as data:
        return len(data["poses"])


def _check(s: FitSettings):
    if not fps_in_range(s.fps):
        raise JobError(f"--fps must be a rate between {FPS_RANGE[0]:g} and {FPS_RANGE[1]:g}, got {s.fps}")
    if isinstance(s.iterations, bool) or not 0 <= s.iterations <= 100:
        raise JobError(f"--iterations must be between 0 and 100, got {s.iterations}")
    if s.up not in ("y", "z"):
        raise JobError(f"--up must be 'y' or 'z', got {s.up!r}")
    if s.backend not in FIT_BACKENDS:
        raise JobError(f"--backend must be one of {FIT_BACKENDS} for fitting, got {s.backend!r}")


def run_fit(specs, s: FitSettings) -> CacheSummary:
    """Fit every cache; returns the summary (per-sequence errors in `written`)."""
    from tqdm import tqdm

    import smplgpu

    t0 = time.perf_counter()
    _check(s)
    plan = _Plan(specs, s, job="fit", discover=find_caches, output_rel=_fit_output_rel, count_frames=_npz_frames)
    summary = plan.summary
    try:
        choice = plan.library.choose("neutral", "smpl")
        model = choice.model
        fp = digest({"job": "fit", "fps": s.fps, "iterations": s.iterations, "backend": resolve_backend(s.backend),
                     "up": s.up, "model": plan.library.fingerprint(), "smplgpu": smplgpu.__version__})
        ledger = LocalLedger(plan, fp)
        todo = [u for u in plan.units if not plan.is_done(u, fp)]
        summary.skipped = len(plan.units) - len(todo)
        bar = tqdm(total=len(todo), unit="sequence", desc="fit", disable=None if s.progress else True,
                   dynamic_ncols=True)
        gender = _gender_from_name(os.path.basename(s.model))
        busy = []

        def run(units):
            for unit in units:
                claim = ledger.claim(unit)
                if claim != "ok":
                    if claim == "busy":
                        busy.append(unit)
                    else:
                        summary.elsewhere += 1
                    continue
                try:
                    _fit_one(unit, s, model, choice.key, gender, fp, ledger, summary)
                except InputFailed as e:
                    ledger.release(unit)
                    if s.strict:
                        raise JobError(str(e)) from None
                    summary.failures.append((e.path, e.reason))
                except OSError as e:
                    ledger.release(unit)
                    if is_disk_full(e):
                        raise JobError(disk_full_message(plan.outdir, e, bar)) from None
                    raise
                bar.update(1)
            return {}

        try:
            until_done(todo, run, lambda: busy)
        finally:
            bar.close()
    finally:
        plan.manifest.close()
        plan.lock.close()
    summary.seconds = time.perf_counter() - t0
    return summary


def _fit_one(unit, s, model, key, gender, fp, ledger, summary):
    try:
        cache = read_cache(unit.path, n_verts=model.n_verts)
        if cache.fps is not None and not fps_in_range(cache.fps):  # written as the fit's mocap_framerate
            raise ValueError(f"its frame rate {cache.fps:g} is not between {FPS_RANGE[0]:g} and "
                             f"{FPS_RANGE[1]:g} fps")
        with np.errstate(invalid="ignore"):
            extent = float(np.abs(cache.vertices).max()) if cache.vertices.size else 0.0
        if not extent <= MAX_COORDINATE:
            raise ValueError(f"vertices reach {extent:.3g}: beyond {MAX_COORDINATE:g} m (or not finite); "
                             "a body in metres lies well inside")
        result = fit(model, cache.vertices, iterations=s.iterations, backend=s.backend, device=s.device)
        with np.errstate(over="ignore"):
            finite = all(np.isfinite(np.asarray(a, np.float32)).all()
                         for a in (result.pose, result.trans, result.betas, result.error))
        if not finite:
            raise ValueError("the fit did not converge to finite parameters (are the vertices in metres?)")
    except (ValueError, TypeError, OSError) as e:
        if isinstance(e, OSError) and is_disk_full(e):
            raise
        raise InputFailed(unit.path, str(e).removeprefix(unit.path + ": ")) from None
    fps = cache.fps or s.fps
    buf = io.BytesIO()
    np.savez(buf, poses=result.pose, trans=result.trans, betas=result.betas[0], gender=np.array(gender),
             mocap_framerate=np.array(fps), surface_model_type=np.array(type_of(model.n_joints)),
             up_axis=np.array(s.up), fit_error=result.error, fit_max_error=result.max_error)
    data = buf.getvalue()
    os.makedirs(os.path.dirname(unit.out), exist_ok=True)
    if os.path.lexists(unit.out) and not ledger.may_replace(unit.rel):
        if not holds_bytes(unit.out, data):  # else a record lost to damage
            raise InputFailed(unit.path, f"{unit.out} exists and was not written by smplgpu: it is not replaced")
    else:
        ledger.record(unit.rel, output=unit.rel, state="writing", job_id=ledger.job_id)
        atomic_write(unit.out, lambda f: f.write(data), ledger.job_id)
    st = os.stat(unit.path)
    ledger.record(unit.rel, output=unit.rel, state="done", input=unit.path, input_size=st.st_size,
                  input_mtime_ns=st.st_mtime_ns, settings=fp, sha256=hashlib.sha256(data).hexdigest(),
                  size=len(data), frames=len(result.pose), fps=fps, model=key,
                  mean_error=float(result.error.mean()), max_error=float(result.max_error.max()))
    ledger.release(unit)
    summary.sequences += 1
    summary.frames += len(result.pose)
    error = f"error mean {result.error.mean() * 1e3:.3f} mm, max {result.max_error.max() * 1e3:.3f} mm"
    summary.written.append((unit.rel, len(result.pose), fps, key, error))
