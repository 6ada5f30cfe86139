"""Jobs that lose nothing: two jobs on one folder, paths that resolve elsewhere, files the
project did not write, name collisions, link loops, damaged outputs and manifests, one
bad input among good ones, and clean one-line errors. A small model keeps these fast."""
import errno
import json
import os
import resource
import subprocess
import sys

import numpy as np
import pytest
from conftest import BACKENDS
from outputs import leftovers, tree

import smplgpu
from smplgpu.core.atomic import temporary_path
from smplgpu.jobs.cache import CacheSettings, JobError, run_cache
from smplgpu.jobs.files import JobLock
from smplgpu.jobs.synth import SynthSettings, run_synth
from smplgpu.synth import dataset as dataset  # noqa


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


# --- two jobs on one folder -----------------------------------------------------------

def test_unit_locks_exclude_and_live_jobs_temporaries_survive(tmp_path):
    a, b = JobLock(str(tmp_path)), JobLock(str(tmp_path))
    assert a.claim("x.pc2") and not b.claim("x.pc2") and b.claim("y.pc2")
    live = temporary_path(str(tmp_path / "x.pc2"), a.id)
    open(live, "wb").close()
    assert b.remove_dead_temporaries() == 0 and os.path.exists(live)  # a is alive
    a.close()
    assert b.claim("x.pc2")  # released with its job
    open(live, "wb").close()  # as if a had been killed with it half-written
    assert b.remove_dead_temporaries() == 1 and not os.path.exists(live)
    b.close()


def test_a_killed_jobs_unit_locks_go_and_held_ones_stay(tmp_path):
    a, b = JobLock(str(tmp_path)), JobLock(str(tmp_path))
    assert a.claim("held.pc2") and b.claim("mine.pc2")
    # a job killed after its manifest record and before its release leaves its unit's lock
    # file with no holder; a resumed job that finds the unit done never claims it again
    killed = os.path.join(b.lock_dir, "unit-" + "0" * 24 + ".lock")
    open(killed, "wb").close()
    b.remove_dead_temporaries()
    assert not os.path.exists(killed)
    assert sorted(os.listdir(b.lock_dir)) == sorted(
        [os.path.basename(a._unit_path("held.pc2")), os.path.basename(b._unit_path("mine.pc2")),
         f"job-{a.id}.lock", f"job-{b.id}.lock"])
    assert not a.claim("mine.pc2") and not b.claim("held.pc2")  # both claims still hold
    a.close()
    b.close()
    assert os.listdir(b.lock_dir) == []


def test_two_cache_jobs_on_one_folder_share_the_work(tmp_path, model_path):
    inputs = corpus(tmp_path / "in", n=24)
    cache([tmp_path / "in"], tmp_path / "clean", model_path)
    args = ["cache", tmp_path / "in", "-o", tmp_path / "shared", "--model", model_path, "--backend", "numpy",
            "--batch", "4", "-q"]
    procs = [subprocess.Popen([sys.executable, "-m", "smplgpu", *map(str, args)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
    assert [r[2] for r in results] == [0, 0], results
    assert tree(tmp_path / "shared") == tree(tmp_path / "clean")
    assert not leftovers(tmp_path / "shared")
    done = [json.loads(line) for line in open(tmp_path / "shared" / "manifest.jsonl")]
    done = [r["unit"] for r in done if r["state"] == "done" and r.get("kind") != "topology"]
    assert sorted(done) == sorted(set(done)) and len(done) == len(inputs)  # each unit computed once


def test_split_synth_runs_share_one_folder(tmp_path):
    kw = dict(count=40, shard_size=10, backend="numpy", progress=False)
    run_synth(SynthSettings(outdir=str(tmp_path / "clean"), **kw))
    run_synth(SynthSettings(outdir=str(tmp_path / "split"), **kw), shards=[0, 2])
    run_synth(SynthSettings(outdir=str(tmp_path / "split"), **kw), shards=[1, 2, 3])
    assert tree(tmp_path / "split") == tree(tmp_path / "clean")
    assert len(smplgpu.synth.dataset.open(tmp_path / "split")) == 40


# --- nothing outside -o, inputs never overwritten ----------------------------------------

def test_output_folder_linked_to_the_inputs_is_refused(tmp_path, model_path):
    np.save(tmp_path / "p.npy", np.zeros((3, 156), np.float32))
    before = (tmp_path / "p.npy").read_bytes()
    os.symlink(tmp_path, tmp_path.parent / (tmp_path.name + "-link"))
    r = cli("cache", tmp_path / "p.npy", "-o", str(tmp_path) + "-link", "--format", "npy",
            "--model", model_path, "--backend", "numpy", "-q")
    assert r.returncode == 2 and "lies in the input tree" in r.stderr
    assert (tmp_path / "p.npy").read_bytes() == before


def test_glob_with_dotdot_writes_nothing_outside(tmp_path, model_path):
    motion(tmp_path / "in" / "w.npz")
    (tmp_path / "x" / "a").mkdir(parents=True)
    os.chdir(tmp_path)
    r = cli("cache", "x/[a]/../../in/*.npz", "-o", "x", "--model", model_path, "--backend", "numpy", "-q")
    assert r.returncode == 2 and "'..' after a wildcard" in r.stderr
    assert sorted(os.listdir(tmp_path / "in")) == ["w.npz"]


def test_output_inside_the_input_tree_is_refused_when_inputs_lie_under_it(tmp_path, model_path):
    corpus(tmp_path / "in", n=2)
    motion(tmp_path / "in" / "out" / "stray.npz")
    with pytest.raises(JobError, match="lies in the input tree"):
        cache([tmp_path / "in"], tmp_path / "in" / "out", model_path)
    os.unlink(tmp_path / "in" / "out" / "stray.npz")  # outputs of its own are not inputs
    assert cache([tmp_path / "in"], tmp_path / "in" / "out", model_path, format="npy").ok
    assert cache([tmp_path / "in"], tmp_path / "in" / "out", model_path, format="npy").skipped == 2


def test_a_link_inside_the_output_folder_cannot_take_an_output_outside(tmp_path, model_path):
    corpus(tmp_path / "in", n=2)
    (tmp_path / "out").mkdir()
    (tmp_path / "elsewhere").mkdir()
    os.symlink(tmp_path / "elsewhere", tmp_path / "out" / "s0")
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path)
    assert [os.path.basename(p) for p, _ in summary.failures] == ["m0.npz"]
    assert "outside the output folder" in summary.failures[0][1]
    assert os.listdir(tmp_path / "elsewhere") == [] and summary.sequences == 1


def test_names_with_spaces_non_ascii_and_non_utf8_bytes_are_cached_and_resumed(tmp_path, model_path):
    names = ["sp ace/ünï/wälk 01.npz", os.fsdecode(b"bad\xff.npz")]  # Linux names are bytes
    for i, name in enumerate(names):
        motion(os.path.join(tmp_path, "in", name), seed=i)
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path)
    assert summary.ok and summary.sequences == 2, summary.report()
    assert os.path.isfile(os.path.join(tmp_path, "out", os.fsdecode(b"bad\xff.pc2")))
    assert cache([tmp_path / "in"], tmp_path / "out", model_path).skipped == 2


# --- start-up cleanup --------------------------------------------------------------------

def test_cleanup_removes_only_dead_jobs_temporaries_after_validation(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    out = tmp_path / "out"
    out.mkdir()
    user = [out / ".tmp-notes.txt", out / ".smplgpu-tmp-mine.txt", out / "s0.tmp-x"]
    for f in user:
        f.write_text("mine")
    dead = temporary_path(str(out / "m0.pc2"), "j1-deadbeef")
    open(dead, "w").close()
    with pytest.raises(ValueError):  # an unusable model: nothing is touched
        cache([tmp_path / "in"], out, tmp_path / "missing.npz")
    assert os.path.exists(dead)
    assert cache([tmp_path / "in"], out, model_path).ok
    assert not os.path.exists(dead) and all(f.read_text() == "mine" for f in user)


# --- name collisions ---------------------------------------------------------------------

def test_per_frame_folders_cannot_collide_with_a_sequence_folder(tmp_path, model_path):
    motion(tmp_path / "in" / "a.npz", frames=2)
    motion(tmp_path / "in" / "a" / "b.npz", frames=3)
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path, format="obj")
    assert summary.ok and summary.sequences == 2
    assert len(os.listdir(tmp_path / "out" / "a.obj.d")) == 2
    assert len(os.listdir(tmp_path / "out" / "a" / "b.obj.d")) == 3
    assert cache([tmp_path / "in"], tmp_path / "out", model_path, format="obj").skipped == 2


def test_reserved_names_and_files_smplgpu_did_not_write_are_never_replaced(tmp_path, model_path):
    motion(tmp_path / "in" / "faces-small.npz")
    motion(tmp_path / "in" / "mine.npz")
    motion(tmp_path / "in" / "ok.npz")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "mine.npy").write_bytes(b"a user's file")
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path, format="npy")
    reasons = {os.path.basename(p): r for p, r in summary.failures}
    assert "reserves" in reasons["faces-small.npz"] and "not written by smplgpu" in reasons["mine.npz"]
    assert (tmp_path / "out" / "mine.npy").read_bytes() == b"a user's file"
    np.testing.assert_array_equal(np.load(tmp_path / "out" / "faces-small.npy"),
                                  smplgpu.load_model(model_path).faces)
    assert summary.sequences == 1


def test_a_folder_of_an_older_layout_is_refused(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "manifest.jsonl").write_text(json.dumps({"output": "s0/m0.pc2", "sha256": "x"}) + "\n")
    with pytest.raises(ValueError, match="older smplgpu"):
        cache([tmp_path / "in"], tmp_path / "out", model_path)


# --- link loops ----------------------------------------------------------------------

@pytest.mark.parametrize("form", ["folder", "glob"])
def test_link_loops_visit_each_real_folder_once(tmp_path, model_path, form):
    inputs = corpus(tmp_path / "in", n=3)
    os.symlink("..", tmp_path / "in" / "s0" / "loop")
    spec = tmp_path / "in" if form == "folder" else str(tmp_path / "in") + "/**/*.npz"
    summary = cache([spec], tmp_path / "out", model_path)
    assert summary.ok and summary.sequences == len(inputs)
    assert len([f for f in tree(tmp_path / "out") if f.endswith(".pc2")]) == len(inputs)


# --- resume checks what is there ---------------------------------------------------------

def test_resume_redoes_truncated_or_altered_outputs(tmp_path, model_path):
    corpus(tmp_path / "in", n=3)
    out = tmp_path / "out"
    cache([tmp_path / "in"], out, model_path)
    clean = tree(out)
    with open(out / "s0" / "m0.pc2", "r+b") as f:
        f.truncate(100)
    summary = cache([tmp_path / "in"], out, model_path)
    assert summary.sequences == 1 and summary.skipped == 2 and tree(out) == clean
    data = bytearray((out / "s1" / "m1.pc2").read_bytes())
    data[-1] ^= 0xFF  # same size, same frame count: only the hash tells
    (out / "s1" / "m1.pc2").write_bytes(bytes(data))
    assert cache([tmp_path / "in"], out, model_path).skipped == 3
    assert cache([tmp_path / "in"], out, model_path, verify=True).sequences == 1 and tree(out) == clean


def test_a_path_spelled_another_way_is_the_same_fingerprint(tmp_path, model_path, monkeypatch):
    """A rerun from another folder, or with 'in/' for 'in', resumes: settings are what
    the paths resolve to, not their spelling (a model file keeps its name: its key)."""
    corpus(tmp_path / "in", n=2)
    assert cache([tmp_path / "in"], tmp_path / "out", model_path).sequences == 2
    monkeypatch.chdir(model_path.parent)
    assert cache([tmp_path / "in"], tmp_path / "out", model_path.name).skipped == 2
    kw = dict(count=4, shard_size=2, backend="numpy", progress=False)
    run_synth(SynthSettings(outdir=str(tmp_path / "d"), model=str(model_path), motion=str(tmp_path / "in"), **kw))
    monkeypatch.chdir(tmp_path)
    again = run_synth(SynthSettings(outdir="d", model=os.path.relpath(model_path), motion="in/", **kw))
    assert again.skipped == 2 and again.written == 0
    odd = tmp_path / os.fsdecode(b"m\xff")  # a model under a name that is not UTF-8
    odd.mkdir()
    os.symlink(model_path, odd / "small.npz")
    assert cache([tmp_path / "in"], tmp_path / "odd", odd / "small.npz").sequences == 2
    assert cache([tmp_path / "in"], tmp_path / "odd", odd).ok


def test_another_backend_is_another_fingerprint(tmp_path, model_path):
    # any backend here besides NumPy (OpenCL where it builds, else Warp's CPU device)
    other = next((b for b, _ in BACKENDS if b != "numpy"), None)
    if other is None:
        pytest.skip("only the NumPy backend runs here")
    corpus(tmp_path / "in", n=2)
    cache([tmp_path / "in"], tmp_path / "out", model_path)
    again = cache([tmp_path / "in"], tmp_path / "out", model_path, backend=other)
    assert again.sequences == 2 and again.skipped == 0
    run_synth(SynthSettings(outdir=str(tmp_path / "d"), count=4, shard_size=2, backend="numpy", progress=False))
    with pytest.raises(ValueError, match="other settings"):
        run_synth(SynthSettings(outdir=str(tmp_path / "d"), count=4, shard_size=2, backend=other,
                                progress=False))


def test_changed_kernels_are_another_fingerprint(tmp_path, model_path, monkeypatch):
    """A rerun whose kernel or backend source changed (same version string, another
    commit) redoes the outputs instead of keeping files of the old kernels beside new ones;
    the digest follows every kernel file's bytes."""
    import shutil

    from smplgpu.jobs import fingerprint
    corpus(tmp_path / "in", n=2)
    cache([tmp_path / "in"], tmp_path / "out", model_path)
    clean = tree(tmp_path / "out")
    assert cache([tmp_path / "in"], tmp_path / "out", model_path).skipped == 2
    monkeypatch.setattr(fingerprint, "code_digest", lambda: "another build")
    again = cache([tmp_path / "in"], tmp_path / "out", model_path)
    assert again.sequences == 2 and again.skipped == 0 and tree(tmp_path / "out") == clean
    monkeypatch.undo()
    kernels = tmp_path / "kernels"
    shutil.copytree(str(fingerprint.importlib.resources.files("smplgpu.kernels")), kernels)
    monkeypatch.setattr(fingerprint.importlib.resources, "files", lambda package: kernels)
    before = fingerprint.code_digest()
    (kernels / "lbs.cl").write_bytes((kernels / "lbs.cl").read_bytes() + b"\n")
    assert fingerprint.code_digest() != before


# --- one bad file fails alone ------------------------------------------------------------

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


# --- clean errors ------------------------------------------------------------------------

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


# --- damaged manifests ---------------------------------------------------------------

def test_damaged_manifest_lines_are_skipped_and_their_units_redone(tmp_path, model_path, caplog):
    corpus(tmp_path / "in", n=4)
    out = tmp_path / "out"
    cache([tmp_path / "in"], out, model_path)
    clean = tree(out)
    lines = open(out / "manifest.jsonl", "rb").read().splitlines(keepends=True)
    damaged = [b"garbage that is not json\n", b"\xff\xfe not utf-8\n", b"[" * 100000 + b"\n"]
    # keep the topology records and two units; the last kept line is torn (a kill mid-append)
    kept = [ln for ln in lines if b"topology" in ln] + [ln for ln in lines if b'"done"' in ln and b"m0" in ln]
    (out / "manifest.jsonl").write_bytes(b"".join(damaged + kept) + lines[-1][:30])
    with caplog.at_level("WARNING", logger="smplgpu"):
        summary = cache([tmp_path / "in"], out, model_path)
    assert summary.skipped == 1 and summary.sequences == 3 and tree(out) == clean
    assert caplog.text.count("damaged line") >= 3
    records = open(out / "manifest.jsonl", "rb").read().splitlines()
    parsed = 0
    for line in records[len(damaged):]:
        try:
            json.loads(line)
            parsed += 1
        except ValueError:
            assert line == lines[-1][:30]  # the torn line stays alone: nothing glued onto it
    assert parsed >= 3 + 3  # the kept records, then one per unit redone (outputs found identical are kept)


def test_synth_appends_one_manifest_line_per_shard(tmp_path):
    run_synth(SynthSettings(outdir=str(tmp_path / "d"), count=30, shard_size=1, backend="numpy",
                            outputs=("joints",), progress=False))
    lines = open(tmp_path / "d" / "manifest.jsonl").read().splitlines()
    assert len(lines) == 32 and [json.loads(line)["state"] for line in lines[:2]] == ["kind", "settings"]


@pytest.mark.parametrize("fmt", ["usd", "obj", "pc2"])
def test_outputs_are_fsynced_before_the_manifest_records_them(tmp_path, model_path, monkeypatch, fmt):
    if fmt == "usd":
        pytest.importorskip("pxr")
    corpus(tmp_path / "in", n=1)
    synced = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    assert cache([tmp_path / "in"], tmp_path / "out", model_path, format=fmt).ok
    out = str(tmp_path / "out" / "s0")
    output = [p for p in synced if ".smplgpu-tmp-" in p and p.startswith(out)]
    assert output, synced  # the temporary (or each frame file in it) before the rename
    assert out in synced  # the folder, after the rename
    manifest = str(tmp_path / "out" / "manifest.jsonl")
    assert synced.index(out) < len(synced) - 1 - synced[::-1].index(manifest)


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


# --- found by an adversarial pass ------------------------------------------------------

def test_a_damaged_manifest_never_makes_a_users_file_ours(tmp_path, model_path):
    corpus(tmp_path / "in", n=2)
    out = tmp_path / "out"
    cache([tmp_path / "in"], out, model_path)
    with open(out / "manifest.jsonl", "ab") as f:
        f.write(b"garbage\n")
    motion(tmp_path / "in" / "d.npz")
    (out / "d.pc2").write_bytes(b"the user's own cache")
    summary = cache([tmp_path / "in"], out, model_path)
    assert (out / "d.pc2").read_bytes() == b"the user's own cache"
    assert [os.path.basename(p) for p, _ in summary.failures] == ["d.npz"]


@pytest.mark.parametrize("job", ["cache", "synth"])
@pytest.mark.parametrize("mine", [b'{"name": "my dataset", "rows": 3}\nnotes of mine\n',
                                  # json.dump writes no newline: the line is read neither as a
                                  # record nor as damage
                                  json.dumps({"name": "my dataset", "rows": 3}).encode()])
def test_a_users_own_manifest_jsonl_is_never_appended_to(tmp_path, model_path, job, mine):
    corpus(tmp_path / "in", n=1)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "manifest.jsonl").write_bytes(mine)
    with pytest.raises(ValueError, match="holds no smplgpu record"):
        if job == "cache":
            cache([tmp_path / "in"], tmp_path / "out", model_path)
        else:
            run_synth(SynthSettings(outdir=str(tmp_path / "out"), count=2, shard_size=2, backend="numpy",
                                    progress=False))
    assert (tmp_path / "out" / "manifest.jsonl").read_bytes() == mine
    assert sorted(os.listdir(tmp_path / "out")) in (["manifest.jsonl"], [".smplgpu-locks", "manifest.jsonl"])


def test_a_blank_manifest_jsonl_is_taken(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    (tmp_path / "blank").mkdir()
    (tmp_path / "blank" / "manifest.jsonl").write_bytes(b"\n  \n")  # nothing in it: taken
    cache([tmp_path / "in"], tmp_path / "blank", model_path)


def test_a_manifest_that_is_a_link_is_refused(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    (tmp_path / "out").mkdir()
    os.symlink(victim, tmp_path / "out" / "manifest.jsonl")
    with pytest.raises(ValueError, match="is a link"):
        cache([tmp_path / "in"], tmp_path / "out", model_path)
    assert victim.read_text() == "keep"


def test_synth_never_replaces_a_shard_it_did_not_write(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "shard_00000.npz").write_bytes(b"mine")
    summary = run_synth(SynthSettings(outdir=str(out), count=20, shard_size=10, backend="numpy", progress=False))
    assert (out / "shard_00000.npz").read_bytes() == b"mine"
    assert [name for name, _ in summary.failures] == ["shard_00000.npz"] and summary.written == 1


def test_jobs_of_other_kinds_do_not_share_a_folder(tmp_path, model_path):
    run_synth(SynthSettings(outdir=str(tmp_path / "d"), count=2, shard_size=2, backend="numpy", progress=False))
    corpus(tmp_path / "in", n=1)
    with pytest.raises(ValueError, match="output of `smplgpu synth`"):
        cache([tmp_path / "in"], tmp_path / "d", model_path)


def test_jobs_of_other_kinds_started_at_once_on_a_new_folder_do_not_share_it(tmp_path):
    """Each saw no manifest yet: the first to open it claims the folder before writing."""
    from smplgpu.jobs.manifest import Manifest
    first = Manifest(str(tmp_path), "cache")
    with pytest.raises(ValueError, match="output of `smplgpu cache`"):
        Manifest(str(tmp_path), "fit")
    first.close()
    Manifest(str(tmp_path), "cache").close()  # a job of its kind shares it


def test_synth_jobs_of_other_settings_started_at_once_on_a_new_folder_do_not_share_it(tmp_path):
    """Each saw no settings record yet: the second to record its settings sees the first's."""
    from smplgpu.jobs.manifest import Manifest
    from smplgpu.jobs.synth import _settings_record
    d = str(tmp_path)
    first, second = Manifest(d, "synth"), Manifest(d, "synth")
    _settings_record(first, SynthSettings(outdir=d, count=10), "fp-a", d, ["neutral"])
    with pytest.raises(ValueError, match="made with other settings"):
        _settings_record(second, SynthSettings(outdir=d, count=20), "fp-b", d, ["neutral"])
    _settings_record(second, SynthSettings(outdir=d, count=10), "fp-a", d, ["neutral"])  # the same: shared
    first.close()
    second.close()
    assert [json.loads(line)["unit"] for line in open(os.path.join(d, "manifest.jsonl"))] == [
        ".smplgpu-job", "settings"]


def test_a_job_on_a_parent_folder_keeps_a_live_nested_jobs_temporaries(tmp_path):
    (tmp_path / "sub").mkdir()
    inner, outer = JobLock(str(tmp_path / "sub")), JobLock(str(tmp_path))
    inner_tmp = temporary_path(str(tmp_path / "sub" / "x.pc2"), inner.id)
    outer_tmp = temporary_path(str(tmp_path / "sub" / "y.pc2"), outer.id)
    open(inner_tmp, "w").close()
    open(outer_tmp, "w").close()
    assert outer.remove_dead_temporaries() == 0 and inner.remove_dead_temporaries() == 0
    assert os.path.exists(inner_tmp) and os.path.exists(outer_tmp)
    inner.close()
    assert outer.remove_dead_temporaries() == 1 and not os.path.exists(inner_tmp)
    outer.close()


def test_a_unit_held_by_another_job_is_finished_before_exit(tmp_path, model_path):
    import threading
    corpus(tmp_path / "in", n=2)
    out = tmp_path / "out"
    out.mkdir()
    other = JobLock(str(out))
    assert other.claim(os.path.join("s0", "m0.pc2"))
    threading.Timer(1.0, other.close).start()  # it dies without doing the unit
    summary = cache([tmp_path / "in"], out, model_path)
    assert summary.ok and summary.sequences == 2 and (out / "s0" / "m0.pc2").exists()


def test_a_refused_job_leaves_nothing_in_the_input_tree(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    with pytest.raises(JobError):
        cache([tmp_path / "in"], tmp_path / "in", model_path)
    assert sorted(os.listdir(tmp_path / "in")) == ["s0"]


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


def _write_many(path, job_id, n):
    from smplgpu.core.atomic import atomic_write
    for _ in range(n):
        atomic_write(path, lambda f: f.write(b"same bytes" * 1000), job_id)


def test_workers_of_one_job_can_write_one_shared_file_at_once(tmp_path):
    """Workers of a distributed job share its id and may write a folder's topology together."""
    import multiprocessing
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_write_many, args=(str(tmp_path / "topology-x.obj"), "j1-0000abcd", 200))
             for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    assert [p.exitcode for p in procs] == [0, 0]
    assert os.listdir(tmp_path) == ["topology-x.obj"]


# --- writer lanes ---------------------------------------------------------------------

def _same_length_corpus(root, n=6, frames=5):
    return [motion(os.path.join(root, f"a{i}.npz"), frames=frames, seed=i) for i in range(n)]


def test_an_interrupt_while_the_lanes_finish_aborts_only_after_they_stop(tmp_path, model_path, monkeypatch):
    """Ctrl-C while the job waits for the lanes' last batches: the outputs are aborted
    once no lane writes, so no input fails for it and no temporary is left."""
    import concurrent.futures
    import threading
    import types

    from smplgpu.formats import writers
    from smplgpu.jobs import cache as cache_job
    _same_length_corpus(tmp_path / "in", n=4, frames=20)
    in_write, aborted, log = threading.Event(), threading.Event(), []
    real_write, real_abort = writers._StreamWriter.write, cache_job._Job.abort

    def write(self, frames):
        in_write.set()
        aborted.wait(0.5)  # a lane still writing when the outputs are aborted would go on here
        log.append("write after abort" if aborted.is_set() else "write")
        return real_write(self, frames)

    def abort(self):
        aborted.set()
        log.append("abort")
        return real_abort(self)

    def wait(futures, *args, **kw):
        if threading.current_thread() is threading.main_thread() and not log:
            in_write.wait(5)
            log.append("interrupt")
            raise KeyboardInterrupt
        return concurrent.futures.wait(futures, *args, **kw)

    monkeypatch.setattr(writers._StreamWriter, "write", write)
    monkeypatch.setattr(cache_job._Job, "abort", abort)
    monkeypatch.setattr(cache_job, "concurrent", types.SimpleNamespace(futures=types.SimpleNamespace(
        wait=wait, ThreadPoolExecutor=concurrent.futures.ThreadPoolExecutor)))
    with pytest.raises(KeyboardInterrupt):
        cache([tmp_path / "in"], tmp_path / "out", model_path, batch=1000, writers=2)
    assert log[0] == "interrupt" and "write after abort" not in log, log
    assert not leftovers(tmp_path / "out")


@pytest.mark.parametrize("failure", ["strict", "disk full"])
def test_a_lane_that_fails_the_job_writes_nothing_after(tmp_path, model_path, monkeypatch, failure):
    """One lane, a batch a sequence: the job stops at the first output's failure, and the
    batches already handed to the lane are not written (nor their outputs made done)."""
    from smplgpu.formats import writers
    _same_length_corpus(tmp_path / "in")
    out = tmp_path / "out"
    out.mkdir()
    if failure == "strict":
        (out / "a0.pc2").write_bytes(b"the user's own file")  # never replaced: fails a0
    else:
        real_write = writers._StreamWriter.write

        def write(self, frames):
            if os.path.basename(self.tmp).endswith("a0.pc2"):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), self.tmp)
            return real_write(self, frames)

        monkeypatch.setattr(writers._StreamWriter, "write", write)
    with pytest.raises(JobError, match="a0" if failure == "strict" else "disk full"):
        cache([tmp_path / "in"], out, model_path, batch=5, writers=1, strict=True)
    assert sorted(p for p in os.listdir(out) if p.endswith(".pc2")) == (["a0.pc2"] if failure == "strict" else [])
    assert not leftovers(out)


def test_write_time_of_rounds_is_each_rounds_own(tmp_path, model_path, monkeypatch):
    """A unit held by another job is done in a second round; the lanes' time of the first
    round is not counted again in the second."""
    import threading
    import time

    from smplgpu.jobs import cache as cache_job
    _same_length_corpus(tmp_path / "in", n=2)
    out = tmp_path / "out"
    out.mkdir()
    other = JobLock(str(out))
    assert other.claim("a0.pc2")
    threading.Timer(0.5, other.close).start()
    real, took = cache_job._Job._write_lane, []

    def slow(self, segments, vertices):
        t0 = time.perf_counter()
        time.sleep(0.3)  # more than the timing's noise
        try:
            return real(self, segments, vertices)
        finally:
            took.append(time.perf_counter() - t0)

    monkeypatch.setattr(cache_job._Job, "_write_lane", slow)
    summary = cache([tmp_path / "in"], out, model_path, batch=1000, writers=1)
    assert summary.ok and summary.sequences == 2
    assert len(took) == 2 and abs(summary.stages["write (summed over lanes)"] - sum(took)) < 0.1, \
        (summary.stages, took)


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
