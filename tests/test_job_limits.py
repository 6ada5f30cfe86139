"""Limits before allocation: inputs that lie about their sizes are refused from their
headers, and --batch is held to what the machine's memory holds (README, "What a job
guarantees").
A small model keeps these fast."""
import os

import job_cases
import numpy as np
import pytest
from job_cases import cache, corpus

import smplgpu
from smplgpu.jobs.cache import CacheSettings
from smplgpu.jobs.errors import JobError

model_path = job_cases.model_path  # the small model every test here takes: a fixture


def test_malformed_parts_and_lying_rates_fail_alone_and_cheaply(tmp_path, model_path):
    import io
    import zipfile

    from smplgpu.formats.motion import estimate_frames
    corpus(tmp_path / "in", n=1)
    np.savez(tmp_path / "in" / "scalar.npz", root_orient=np.array(1.0), pose_body=np.zeros((3, 63)))
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**8,)})
    with zipfile.ZipFile(tmp_path / "in" / "rate.npz", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("poses.npy", np.lib.format.header_data_from_array_1_0(np.zeros((2, 72))) and b"")
        z.writestr("mocap_framerate.npy", header.getvalue() + bytes(8 * 10**6))
    assert estimate_frames(tmp_path / "in" / "rate.npz", 30.0) == 0  # refused before decompressing
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path)
    assert sorted(os.path.basename(p) for p, _ in summary.failures) == ["rate.npz", "scalar.npz"]
    assert summary.sequences == 1


@pytest.mark.parametrize("writers, held", [(1, 9), (4, 15)])
def test_the_memory_check_counts_the_batches_in_the_lanes(monkeypatch, writers, held):
    """scheduler.py's bound: (queue_depth 2 + 5 + 2 a writer lane) batches of vertices."""
    from smplgpu.jobs import cache as cache_job
    model = smplgpu.synthetic_model(n_verts=200, n_joints=52, n_betas=16, seed=4)
    s = CacheSettings(outdir="unused", batch=1000, writers=writers)
    per_batch = 1000 * model.n_verts * 3 * 4
    # half of memory holds one batch fewer than the job may hold
    pages = 2 * (held - 1) * per_batch // 4096
    monkeypatch.setattr(os, "sysconf", lambda name: 4096 if name == "SC_PAGE_SIZE" else pages)
    with pytest.raises(JobError, match=f"at most --batch {1000 * (held - 1) // held}"):
        cache_job._check_memory(s, model)
    monkeypatch.setattr(os, "sysconf", lambda name: 4096 if name == "SC_PAGE_SIZE" else pages + 2 * per_batch)
    cache_job._check_memory(s, model)
