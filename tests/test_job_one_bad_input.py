"""One bad input fails alone, named; everything else stops the job with one line and
exit status 2, and a rerun finishes the rest (README, "What a job guarantees").
A small model keeps these fast."""
import os
import resource
import subprocess

import job_cases
import numpy as np
import pytest
from job_cases import cache, cli, corpus, motion
from outputs import leftovers, tree

from smplgpu.jobs.errors import JobError
from smplgpu.jobs.synth import SynthSettings, run_synth

model_path = job_cases.model_path  # the small model every test here takes: a fixture


def test_bad_files_fail_alone_and_named(tmp_path, model_path):
    good = corpus(tmp_path / "in", n=3)
    motion(tmp_path / "in" / "huge.npz", poses=np.full((5, 156), 1e300))
    motion(tmp_path / "in" / "slow.npz", frames=400, mocap_framerate=np.array(1e-3))
    (tmp_path / "in" / "tiny.npz").write_bytes(_lying_npz())
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "s1").write_text("a file where a folder is needed")
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path, fps=30.0)
    failed = {os.path.basename(p): r for p, r in summary.failures}
    assert set(failed) == {"huge.npz", "slow.npz", "tiny.npz", "m1.npz"}, failed
    assert "float32" in failed["huge.npz"] and "over the limit" in failed["slow.npz"]
    assert "declares" in failed["tiny.npz"] or "expands" in failed["tiny.npz"]
    assert "writing" in failed["m1.npz"]
    assert summary.sequences == len(good) - 1
    with pytest.raises(JobError, match="huge.npz"):
        cache([tmp_path / "in"], tmp_path / "out2", model_path, fps=30.0, strict=True)


@pytest.mark.parametrize("fmt", ["mdd", "usd"])
def test_frame_rates_beyond_float32_times_fail_alone_and_named(tmp_path, model_path, fmt):
    """A file's rate is held to the --fps range: an MDD of a 1e-300 fps file had Inf times."""
    motion(tmp_path / "in" / "good.npz")
    for name, fps in (("tiny", 1e-300), ("huge", 1e39), ("zero", 0.0)):
        motion(tmp_path / "in" / f"{name}.npz", mocap_framerate=np.array(fps))
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path, format=fmt)
    failed = {os.path.basename(p): r for p, r in summary.failures}
    assert set(failed) == {"tiny.npz", "huge.npz", "zero.npz"} and summary.sequences == 1, failed
    assert all("frame rate" in r for r in failed.values())


def _lying_npz() -> bytes:
    """A 344-byte-class .npz whose `poses` header claims 10^9 × 72 float64 frames."""
    import io
    import zipfile
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (10**9, 72)})
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("poses.npy", header.getvalue() + bytes(64))
        z.writestr("trans.npy", header.getvalue())
    return buf.getvalue()


def test_synth_names_skipped_motion_files_and_goes_on(tmp_path, caplog):
    motion_dir = tmp_path / "motion"
    for i in range(3):
        motion(motion_dir / f"m{i}.npz", frames=10, seed=i)
    (motion_dir / "broken.npz").write_bytes(b"PK\x03\x04 not a zip")
    with caplog.at_level("WARNING", logger="smplgpu"):
        summary = run_synth(SynthSettings(outdir=str(tmp_path / "d"), count=20, shard_size=10, backend="numpy",
                                          motion=str(motion_dir), progress=False))
    assert summary.written == 2
    assert "broken.npz" in caplog.text


@pytest.mark.parametrize("case", ["outdir-file", "manifest-dir", "batch", "fps", "width", "height"])
def test_clean_one_line_errors(tmp_path, model_path, case):
    corpus(tmp_path / "in", n=1)
    out = tmp_path / "out"
    base = ["cache", tmp_path / "in", "-o", out, "--model", model_path, "--backend", "numpy", "-q"]
    if case == "outdir-file":
        out.write_text("x")
        args, expect = base, "is a file"
    elif case == "manifest-dir":
        (out / "manifest.jsonl").mkdir(parents=True)
        args, expect = base, "manifest must be a file"
    elif case == "batch":
        args, expect = base + ["--batch", "100000000"], "--batch"
    elif case == "fps":
        args, expect = base + ["--fps", "inf"], "--fps"
    else:
        args = ["synth", "-o", out, "--count", "3", "--backend", "numpy", "-q",
                "--width" if case == "width" else "--height", "0"]
        expect = "--width and --height"
    r = cli(*args)
    assert r.returncode == 2 and expect in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("writers, fmt", [(1, "pc2"), (3, "pc2"), (1, "usd")])
def test_file_size_limit_stops_cleanly_and_a_rerun_finishes(tmp_path, model_path, writers, fmt):
    """Also with several writer lanes, each meeting the limit while the others write, and
    for USD, whose library reports the write error as a Tf error of its own."""
    corpus(tmp_path / "in", n=4)
    cache([tmp_path / "in"], tmp_path / "clean", model_path, format=fmt)
    out = tmp_path / "out"

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (6000, 6000))

    args = ["cache", tmp_path / "in", "-o", out, "--model", model_path, "--backend", "numpy", "-q",
            "--writers", str(writers), "--format", fmt]
    r = cli(*args, preexec_fn=limit)
    assert r.returncode == 2 and "file-size limit" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not leftovers(out)
    assert cli(*args).returncode == 0
    assert tree(out) == tree(tmp_path / "clean")


def test_fit_past_a_file_size_limit_says_so_without_a_vertex_estimate(tmp_path, model_path):
    # a fit's outputs are parameters, and its progress counts sequences: no "need about"
    corpus(tmp_path / "in", n=2)
    cache([tmp_path / "in"], tmp_path / "caches", model_path, format="npy")
    args = ["fit", tmp_path / "caches", "-o", tmp_path / "fits", "--model", model_path, "--backend", "numpy",
            "--iterations", "0", "-q"]
    r = cli(*args, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (200, 200)))
    assert r.returncode == 2 and "file-size limit" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "need about" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not leftovers(tmp_path / "fits")


def test_synth_past_a_file_size_limit_stops_cleanly_and_a_rerun_finishes(tmp_path):
    args = ["synth", "--count", "30", "--shard-size", "10", "--outputs", "vertices", "--backend", "numpy", "-q"]
    assert cli(*args, "-o", tmp_path / "clean").returncode == 0
    r = cli(*args, "-o", tmp_path / "out",
            preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000)))
    assert r.returncode == 2 and "file-size limit" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not leftovers(tmp_path / "out")
    assert cli(*args, "-o", tmp_path / "out").returncode == 0
    assert tree(tmp_path / "out") == tree(tmp_path / "clean")


def test_disk_full_on_a_small_tmpfs(tmp_path, model_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (the RLIMIT_FSIZE test covers the path)")
    try:
        corpus(tmp_path / "in", n=6)
        r = cli("cache", tmp_path / "in", "-o", mnt / "out", "--model", model_path, "--backend", "numpy", "-q")
        assert r.returncode == 2 and "disk full" in r.stderr and "MiB" in r.stderr, r.stderr
        assert not leftovers(mnt / "out")
    finally:
        subprocess.run(["umount", str(mnt)])


def test_read_only_output_folder_is_one_clean_line(tmp_path, model_path):
    mnt = tmp_path / "ro"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(mnt)],
                      capture_output=True).returncode:
        pytest.skip("cannot mount a read-only tmpfs here")
    try:
        corpus(tmp_path / "in", n=1)
        for target in (mnt, mnt / "sub"):
            r = cli("cache", tmp_path / "in", "-o", target, "--model", model_path, "--backend", "numpy", "-q")
            assert r.returncode == 2 and "Traceback" not in r.stderr and str(target) in r.stderr, r.stderr
            assert len(r.stderr.strip().splitlines()) == 1
    finally:
        subprocess.run(["umount", str(mnt)])
