"""`smplgpu fit`: vertex caches (NPY, PC2, MDD, USD, folders of OBJ/PLY frames) back to
AMASS-style `.npz` (poses, trans, betas, gender, mocap_framerate) that `smplgpu cache`
reads, one per sequence, mirroring the input tree. The same job shape and guarantees as
`cache` (plan, locks, manifest, resume, one failure policy); a sequence gets one body
(betas shared over its frames)."""
from __future__ import annotations

import io
import os
from dataclasses import dataclass

import numpy as np

from ..core.atomic import is_disk_full
from ..core.families import type_of
from ..core.limits import check_extent
from ..engine import Engine
from ..fitting.fitter import BACKENDS as FIT_BACKENDS
from ..fitting.fitter import fit, resolve_backend
from ..formats.motion import FPS_RANGE, fps_in_range
from ..formats.readers import MESH_EXTENSIONS, READERS, declared_up_axis, read_cache
from ..formats.writers import UP_AXES
from .cache import CacheSummary
from .commit import InputChanged, commit_bytes, input_identity
from .errors import InputFailed, JobError, disk_full_message
from .files import find_files, is_reserved_name
from .kind import JobKind
from .run import run_job
from .settings import JobSettings


@dataclass
class FitSettings(JobSettings):
    outdir: str
    model: str = "default"
    fps: float = 30.0  # of inputs whose format stores none (NPY, PC2, OBJ/PLY)
    iterations: int = 4
    backend: str = "auto"
    device: str | None = None
    # The up axis of the caches' coordinates, written as `up_axis`. None: the axis a cache
    # declares (USD upAxis), else z (AMASS's convention) for formats that declare none.
    # "y"/"z": that axis; a cache declaring the other fails.
    up: str | None = None
    strict: bool = False
    progress: bool = True
    verify: bool = False

    def check(self) -> None:
        self.check_fps(self.fps)
        if isinstance(self.iterations, bool) or not 0 <= self.iterations <= 100:
            raise JobError(f"--iterations must be between 0 and 100, got {self.iterations}")
        if self.up is not None and self.up not in UP_AXES:
            raise JobError(f"--up must be 'y' or 'z' (or unset: each cache's own axis), got {self.up!r}")
        if self.backend not in FIT_BACKENDS:
            raise JobError(f"--backend must be one of {FIT_BACKENDS} for fitting, got {self.backend!r}")

    def output_settings(self) -> dict:
        return {"fps": self.fps, "iterations": self.iterations, "up": self.up}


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


@dataclass
class FitWorker:
    """The model every sequence is fitted with, its key and gender (the library's
    choice: the gender outputs record is that model's own), an engine of the fit's
    backend and device (for the compute identity), and why this model of a folder of
    several genders (for the summary; empty otherwise)."""

    model: object
    key: str
    gender: str
    engine: Engine
    note: str = ""


class FitJob(JobKind):
    """`smplgpu fit` as a kind of job (see JobKind): a unit is a sequence."""

    name = "fit"
    progress_unit, progress_scale = "sequence", False

    def discover(self) -> list:
        return find_caches(self.specs)

    def output_name(self, rel: str) -> str:
        return _fit_output_rel(rel)

    def count_frames(self, path: str) -> int:
        return _npz_frames(path)

    def prepare(self, library) -> FitWorker:
        s = self.settings
        choice = library.choose("neutral", "smpl")  # a folder's neutral model where it has one
        engine = Engine(choice.model, backend=resolve_backend(s.backend), device=s.device)
        return FitWorker(choice.model, choice.key, choice.gender, engine, _gender_note(library, choice))

    def identity_engine(self, state: FitWorker):
        return state.engine

    def new_summary(self) -> CacheSummary:
        return CacheSummary()

    def work(self, units, ledger, state, bar, summary) -> dict:
        for unit in units:
            if not ledger.take(unit):
                continue
            try:
                _fit_one(unit, self.settings, state, ledger, summary)
            except InputChanged as e:
                if ledger.redo(unit):  # until_done does it again, once
                    continue
                self._input_failed(ledger, unit, summary, e.path, str(e).removeprefix(e.path + ": "))
            except InputFailed as e:
                self._input_failed(ledger, unit, summary, e.path, e.reason)
            except OSError as e:
                ledger.release(unit)
                if is_disk_full(e):
                    raise JobError(disk_full_message(ledger.outdir, e)) from None
                raise
            bar.update(1)
        return {}

    def _input_failed(self, ledger, unit, summary, path, reason):
        ledger.release(unit)
        if self.settings.strict:
            raise JobError(f"{path}: {reason}")
        summary.failures.append((path, reason))


def _gender_note(library, choice) -> str:
    """Why a fit with a folder of several genders' models uses `choice`: a cache does
    not say which of them it was made with."""
    genders = library.genders()
    if library.files is None or len(genders) < 2:
        return ""
    unknown = f"a cache does not say which of the folder's genders ({', '.join(genders)}) it was made with"
    if choice.gender == "neutral":
        return f"the neutral model: {unknown}"
    return f"the {choice.gender} model: {unknown}, and the folder has no neutral model that can pose it"


def run_fit(specs, s: FitSettings) -> CacheSummary:
    """Fit every cache; returns the summary (per-sequence errors in `written`)."""
    return run_job(FitJob(s, specs))


def _up_axis_of(path, up: str | None) -> str:
    """The up axis of the cache at `path`: the one it declares (USD upAxis), else `up`,
    else z (AMASS's convention). A declared axis other than `up` is a ValueError: the
    fit would record, and a re-cache declare, an axis the points do not have."""
    found = declared_up_axis(path)
    if found is None:
        return up or "z"
    declared, authored = found
    if up is not None and up != declared:
        says = (f"the file declares upAxis {declared.upper()}" if authored else
                f"the file authors no upAxis, so it is USD's fallback, {declared.upper()}, for every USD reader")
        raise ValueError(f"{says}; --up says {up}: leave --up out to take the file's axis")
    return declared


def _fit_one(unit, s: FitSettings, state: FitWorker, ledger, summary):
    model, key = state.model, state.key
    try:
        source = input_identity(unit.path, with_hash=s.verify)
        up = _up_axis_of(unit.path, s.up)
        cache = read_cache(unit.path, n_verts=model.n_verts)
        if cache.fps is not None and not fps_in_range(cache.fps):  # written as the fit's mocap_framerate
            raise ValueError(f"its frame rate {cache.fps:g} is not between {FPS_RANGE[0]:g} and "
                             f"{FPS_RANGE[1]:g} fps")
        check_extent("vertices", cache.vertices)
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
    np.savez(buf, poses=result.pose, trans=result.trans, betas=result.betas[0], gender=np.array(state.gender),
             mocap_framerate=np.array(fps), surface_model_type=np.array(type_of(model.n_joints)),
             up_axis=np.array(up), fit_error=result.error, fit_max_error=result.max_error)
    try:
        commit_bytes(ledger, unit.rel, unit.out, buf.getvalue(), source=source, settings=ledger.fp,
                     frames=len(result.pose), fps=fps, model=key, mean_error=float(result.error.mean()),
                     max_error=float(result.max_error.max()))
    except ValueError as e:  # what is at the output is not ours
        raise InputFailed(unit.path, str(e)) from None
    ledger.release(unit)
    summary.sequences += 1
    summary.frames += len(result.pose)
    error = f"error mean {result.error.mean() * 1e3:.3f} mm, max {result.max_error.max() * 1e3:.3f} mm"
    if state.note:
        error += f"; {state.note}"
    summary.written.append((unit.rel, len(result.pose), fps, key, error))
