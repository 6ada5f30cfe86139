"""`smplgpu demo`: the whole main job on the built-in free body, from nothing: sample
motions, vertex caches in every format, and pictures of the result."""
from __future__ import annotations

import io
import os

import numpy as np

from ..core.loaders import load_model
from ..render import contact_sheet, render, write_gif, write_png
from ..synth.procedural import MOTIONS, generate, write_amass
from .cache import CacheSettings, run_cache
from .commit import commit_bytes
from .files import JobLock, is_inside, prepare_output_folder, resolve_output
from .ledger import LocalLedger
from .manifest import Manifest

STREAM_FORMATS = ("pc2", "mdd", "usd", "npy")
FRAME_FORMATS = ("obj", "ply")  # a file per frame: shown on one short sequence


def run_demo(outdir="smplgpu-demo", backend="auto", device=None, sequences=6, seconds=3.0, fps=30.0,
             progress=True, size=192):
    """Returns {what: path} of everything written. The files beside the caches (motions,
    pictures) are recorded in the folder's manifest as the cache jobs record theirs: a
    file at one of their paths that no demo wrote is a user's and is never replaced."""
    outdir = prepare_output_folder(outdir)  # the real folder: every check and write below is in it
    # the demo's lock, as a job's: a killed demo's temporaries are told from a live one's
    # and removed by the next run
    with JobLock(outdir) as lock:
        record = Manifest(outdir, "demo")
        try:
            lock.remove_dead_temporaries()
            return _run_demo(outdir, LocalLedger(lock, record), backend, device, sequences, seconds, fps,
                             progress, size)
        finally:
            record.close()


def _owned_write(ledger, rel, write) -> str:
    """write(fileobj)'s bytes at OUTDIR/rel, through the one commit path (jobs.commit):
    a file there that is not the demo's own is never replaced."""
    path = resolve_output(ledger.outdir, rel)  # a link inside -o never leads outside it
    buf = io.BytesIO()
    write(buf)
    commit_bytes(ledger, rel, path, buf.getvalue())
    return path


def _run_demo(outdir, ledger, backend, device, sequences, seconds, fps, progress, size):
    motion = os.path.join(outdir, "motion")
    paths = []
    for i in range(sequences):
        kind = MOTIONS[i % len(MOTIONS)]
        seq = generate(kind, seconds, fps, seed=i)
        paths.append(_owned_write(ledger, os.path.join("motion", f"{kind}_{i:03d}.npz"),
                                  lambda f, s=seq: write_amass(s, f)))
    short = os.path.join(outdir, "motion_short")
    wave = generate("wave", seconds=1.0, fps=10.0, seed=0)
    _owned_write(ledger, os.path.join("motion_short", "wave_short.npz"), lambda f: write_amass(wave, f))
    written = {"motion": motion}
    for fmt in STREAM_FORMATS + FRAME_FORMATS:
        out = resolve_output(outdir, os.path.join("caches", fmt))
        if not is_inside(os.path.realpath(out), outdir):
            raise ValueError(f"{out} resolves to {os.path.realpath(out)}, outside the output folder {outdir}")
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
    written["contact sheet"] = _owned_write(ledger, "contact_sheet.png",
                                            lambda f: write_png(contact_sheet(sheet, len(picks)), f))
    walk = np.asarray(caches[0])
    # one framing for the whole clip, following the walker
    center = walk.mean(axis=1)
    extent = 1.2 * np.ptp(walk - center[:, None], axis=1).max()
    frames = render(walk, model.faces, size=size, center=center, extent=extent)
    written["animation"] = _owned_write(ledger, "walk.gif", lambda f: write_gif(frames, f, fps=fps))
    return written
