"""What the job-guarantee tests (tests/test_job_*.py) share: a small model, motion files,
a corpus, and the cache job and command line as they call them."""
import os
import subprocess
import sys

import numpy as np
import pytest

import smplgpu
from smplgpu.jobs.cache import CacheSettings, run_cache


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "small.npz"
    smplgpu.synthetic_model(n_verts=200, n_joints=52, n_betas=16, seed=4).save_npz(path)
    return path


def motion(path, frames=5, seed=0, **extra):
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    arrays = dict(poses=rng.normal(0, 0.3, (frames, 156)), trans=rng.normal(0, 0.5, (frames, 3)),
                  betas=rng.normal(0, 1, 16), gender=np.array("male"), mocap_framerate=np.array(30.0))
    arrays.update(extra)
    np.savez(path, **arrays)
    return path


def corpus(root, n=6):
    return [motion(os.path.join(root, f"s{i % 2}", f"m{i}.npz"), frames=3 + i, seed=i) for i in range(n)]


def cache(specs, out, model_path, **kw):
    kw.setdefault("backend", "numpy")
    return run_cache([str(s) for s in specs], CacheSettings(outdir=str(out), model=str(model_path),
                                                            progress=False, **kw))


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "smplgpu", *map(str, args)], capture_output=True,
                          text=True, **kw)


def same_length_corpus(root, n=6, frames=5):
    return [motion(os.path.join(root, f"a{i}.npz"), frames=frames, seed=i) for i in range(n)]
