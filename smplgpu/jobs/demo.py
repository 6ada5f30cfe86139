"""`smplgpu demo`: the whole main job on the built-in free body, from nothing: sample
motions, vertex caches in every format, and pictures of the result."""
from __future__ import annotations

import hashlib
import io
import os

import numpy as np

from ..core.atomic import atomic_write, holds_bytes
from ..core.loaders import load_model
from ..render import contact_sheet, render, write_gif, write_png
from ..synth.procedural import MOTIONS, generate, write_amass
from .cache import CacheSettings, run_cache
from .files import JobLock, prepare_output_folder
from .manifest import Manifest

STREAM_FORMATS = ("pc2", "mdd", "usd", "npy")
FRAME_FORMATS = ("obj", "ply")  # a file per frame: shown on one short sequence


def run_demo(outdir="smplgpu-demo", backend="auto", device=None, sequences=6, seconds=3.0, fps=30.0,
             progress=True, size=192):
    """Returns {what: path} of everything written. The files beside the caches (motions,
    pictures) are recorded in OUTDIR/manifest.jsonl as the cache jobs record theirs: a
    file at one of their paths that no demo wrote is a user's and is never replaced."""
    prepare_output_folder(outdir)
    # the demo's lock, as a job's: a killed demo's temporaries are told from a live one's
    # and removed by the next run
    with JobLock(outdir) as lock:
        record = Manifest(outdir, "demo")
        try:
            lock.remove_dead_temporaries()
            return _run_demo(outdir, record, lock, backend, device, sequences, seconds, fps, progress, size)
        finally:
            record.close()


def _owned_write(outdir, record, lock, rel, write) -> str:
    """write(fileobj)'s bytes at OUTDIR/rel, unless a file there is not the demo's own
    (one that holds exactly these bytes is kept and recorded, as the cache job does)."""
    path = os.path.join(outdir, rel)
    buf = io.BytesIO()
    write(buf)
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    if os.path.lexists(path) and record.get(rel) is None:
        if not holds_bytes(path, data):
            raise ValueError(f"{path} exists and was not written by smplgpu demo: it is not replaced "
                             "(choose another -o or move it away)")
    else:
        record.append(rel, output=rel, state="writing")  # a rerun knows the path is the demo's
        atomic_write(path, lambda f: f.write(data), lock.id)
    record.append(rel, output=rel, state="done", sha256=digest)
    return path


def _run_demo(outdir, record, lock, backend, device, sequences, seconds, fps, progress, size):
    motion = os.path.join(outdir, "motion")
    paths = []
    for i in range(sequences):
        kind = MOTIONS[i % len(MOTIONS)]
        seq = generate(kind, seconds, fps, seed=i)
        paths.append(_owned_write(outdir, record, lock, os.path.join("motion", f"{kind}_{i:03d}.npz"),
                                  lambda f, s=seq: write_amass(s, f)))
    short = os.path.join(outdir, "motion_short")
    wave = generate("wave", seconds=1.0, fps=10.0, seed=0)
    _owned_write(outdir, record, lock, os.path.join("motion_short", "wave_short.npz"), lambda f: write_amass(wave, f))
    written = {"motion": motion}
    for fmt in STREAM_FORMATS + FRAME_FORMATS:
        out = os.path.join(outdir, "caches", fmt)
        summary = run_cache([motion if fmt in STREAM_FORMATS else short], CacheSettings(
            outdir=out, model="default", format=fmt, backend=backend, device=device, progress=progress))
        if not summary.ok:
            raise RuntimeError(f"demo cache ({fmt}) failed:\n{summary.report()}")
        written[f"caches ({fmt})"] = out
    model = load_model("default")
    caches = [np.load(os.path.join(outdir, "caches", "npy", os.path.basename(p).replace(".npz", ".npy")),
                      mmap_mode="r") for p in paths]
    picks = np.linspace(0, len(caches[0]) - 1, 5).astype(int)
    sheet = render(np.concatenate([c[picks] for c in caches]), model.faces, size=size)
    written["contact sheet"] = _owned_write(outdir, record, lock, "contact_sheet.png",
                                            lambda f: write_png(contact_sheet(sheet, len(picks)), f))
    walk = np.asarray(caches[0])
    # one framing for the whole clip, following the walker
    center = walk.mean(axis=1)
    extent = 1.2 * np.ptp(walk - center[:, None], axis=1).max()
    frames = render(walk, model.faces, size=size, center=center, extent=extent)
    written["animation"] = _owned_write(outdir, record, lock, "walk.gif", lambda f: write_gif(frames, f, fps=fps))
    return written
