"""`smplgpu demo`: the whole main job on the built-in free body, from nothing: sample
motions, vertex caches in every format, and pictures of the result."""
from __future__ import annotations

import os

import numpy as np

from .cache_job import CacheSettings, run_cache
from .loaders import load_model
from .procedural import generate, write_amass_npz, write_sample_motions
from .render import contact_sheet, render, save_gif, save_png

STREAM_FORMATS = ("pc2", "mdd", "usd", "npy")
FRAME_FORMATS = ("obj", "ply")  # a file per frame: shown on one short sequence


def run_demo(outdir="smplgpu-demo", backend="auto", device=None, sequences=6, seconds=3.0, fps=30.0,
             progress=True, size=192):
    """Returns {what: path} of everything written."""
    motion = os.path.join(outdir, "motion")
    paths = write_sample_motions(motion, count=sequences, seconds=seconds, fps=fps)
    short = os.path.join(outdir, "motion_short")
    write_amass_npz(generate("wave", seconds=1.0, fps=10.0, seed=0), os.path.join(short, "wave_short.npz"))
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
    written["contact sheet"] = os.path.join(outdir, "contact_sheet.png")
    save_png(contact_sheet(sheet, len(picks)), written["contact sheet"])
    walk = np.asarray(caches[0])
    # one framing for the whole clip, following the walker
    center = walk.mean(axis=1)
    extent = 1.2 * np.ptp(walk - center[:, None], axis=1).max()
    frames = render(walk, model.faces, size=size, center=center, extent=extent)
    written["animation"] = os.path.join(outdir, "walk.gif")
    save_gif(frames, written["animation"], fps=fps)
    return written
