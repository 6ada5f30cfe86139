"""`smplgpu cache` end to end: a generated AMASS-style corpus through every format,
read back by independent readers and compared with the reference; kill and resume."""
import dataclasses
import os
import signal
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import BACKENDS, TOLERANCE
from corpus import write_corpus

import smplgpu
from smplgpu.formats.motion import pose_for_model, read_motion
from smplgpu.jobs.cache import CacheSettings, run_cache


@pytest.fixture(scope="module")
def model_folder(tmp_path_factory):
    """Two SMPL-H-size models (52 joints, 16 betas), told apart by gender in the name."""
    d = tmp_path_factory.mktemp("models")
    for gender, seed in (("male", 11), ("female", 12)):
        smplgpu.synthetic_model(n_joints=52, n_betas=16, seed=seed).save_npz(d / f"SMPLH_{gender.upper()}.npz")
    return d


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    return root, write_corpus(root, 200, seed=1)


def read_pc2(path):
    with open(path, "rb") as f:
        magic, version, n_verts, start, rate, n_frames = struct.unpack("<12siiffi", f.read(32))
        assert magic == b"POINTCACHE2\0" and version == 1 and start == 0.0 and rate == 1.0
        data = np.frombuffer(f.read(), dtype="<f4")
    assert data.size == n_frames * n_verts * 3
    return data.reshape(n_frames, n_verts, 3)


def read_mdd(path):
    with open(path, "rb") as f:
        n_frames, n_verts = struct.unpack(">ii", f.read(8))
        times = np.frombuffer(f.read(4 * n_frames), dtype=">f4")
        data = np.frombuffer(f.read(), dtype=">f4")
    assert data.size == n_frames * n_verts * 3
    return times, data.reshape(n_frames, n_verts, 3)


def expected_vertices(model, path, frames):
    seq = read_motion(path)
    pose = pose_for_model(seq.pose, model.joint_names)[frames]
    betas = np.zeros(model.n_betas)
    betas[: seq.betas.size] = seq.betas[: model.n_betas]
    return smplgpu.reference.forward(model, pose, np.tile(betas, (len(frames), 1)), seq.trans[frames]).vertices


def test_corpus_to_pc2_every_cache_matches_reference(corpus, model_folder, tmp_path):
    root, good = corpus
    out = tmp_path / "out"
    summary = run_cache([root], CacheSettings(outdir=str(out), model=str(model_folder), format="pc2",
                                              batch=512, progress=False))
    assert summary.sequences == len(good) and summary.frames == sum(f for f, _ in good.values())
    failed = sorted(os.path.basename(p) for p, _ in summary.failures)
    assert failed == ["empty.npz", "nan.npz", "nokeys.npz", "truncated.npz", "width.npz"]
    models = {g: smplgpu.load_model(model_folder / f"SMPLH_{g.upper()}.npz") for g in ("male", "female")}
    for path, (frames, _) in good.items():
        rel = os.path.relpath(path, root).replace(".npz", ".pc2")
        cache = read_pc2(out / rel)
        assert cache.shape == (frames, 6890, 3)
        gender = read_motion(path).gender
        check = sorted({0, frames - 1})
        np.testing.assert_allclose(cache[check], expected_vertices(models[gender], path, check),
                                   atol=TOLERANCE["vertices"], rtol=0)
        assert (out / os.path.dirname(rel) / "topology-SMPLH_MALE.obj").exists() or gender == "female"
    assert not [f for _, _, fs in os.walk(out) for f in fs if f.startswith(".smplgpu-tmp")]
    # a rerun finds everything complete
    again = run_cache([root], CacheSettings(outdir=str(out), model=str(model_folder), progress=False))
    assert again.skipped == len(good) and again.sequences == 0


@pytest.fixture(scope="module")
def few(tmp_path_factory):
    root = tmp_path_factory.mktemp("few")
    good = write_corpus(root, 3, seed=2, max_frames=6, broken=False)
    model = smplgpu.synthetic_model(n_joints=52, n_betas=16, seed=11)
    model.save_npz(root.parent / "smplh_neutral.npz")
    return root, good, model, root.parent / "smplh_neutral.npz"


def _run(few, tmp_path, fmt, **kw):
    root, good, model, model_path = few
    out = tmp_path / fmt
    summary = run_cache([root], CacheSettings(outdir=str(out), model=str(model_path), format=fmt,
                                              progress=False, **kw))
    assert summary.ok and summary.sequences == len(good)
    return root, good, model, out


def test_mdd(few, tmp_path):
    root, good, model, out = _run(few, tmp_path, "mdd", fps=25.0)
    for path in good:
        times, cache = read_mdd(out / os.path.relpath(path, root).replace(".npz", ".mdd"))
        from smplgpu.formats.motion import resample
        seq = resample(read_motion(path), 25.0)
        assert len(cache) == seq.n_frames
        np.testing.assert_allclose(times, np.arange(seq.n_frames) / 25.0, rtol=1e-6)
        ref = smplgpu.reference.forward(model, seq.pose, np.tile(seq.betas, (seq.n_frames, 1)), seq.trans)
        np.testing.assert_allclose(cache, ref.vertices, atol=TOLERANCE["vertices"], rtol=0)


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_npy_memory_mappable(few, tmp_path, dtype):
    root, good, model, out = _run(few, tmp_path, "npy", dtype=dtype)
    for path, (frames, _) in good.items():
        rel = os.path.relpath(path, root).replace(".npz", ".npy")
        cache = np.load(out / rel, mmap_mode="r")
        assert cache.dtype == np.dtype(dtype) and cache.shape == (frames, 6890, 3)
        tol = TOLERANCE["vertices"] if dtype == "float32" else 4e-3  # float16 near 2 m
        np.testing.assert_allclose(cache, expected_vertices(model, path, list(range(frames))), atol=tol, rtol=0)
        faces = np.load(out / os.path.dirname(rel) / "faces-smplh_neutral.npy")
        np.testing.assert_array_equal(faces, model.faces)


@pytest.mark.parametrize("up", ["source", "y", "z"])
def test_usd_read_back_with_pxr_declares_up_axis(few, tmp_path, up):
    """AMASS input is Z-up: `source` keeps the coordinates and says Z; `y` rotates them
    (x, y, z) -> (x, z, -y) and says Y."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom
    root, good, model, out = _run(few, tmp_path, "usd", up=up)
    path, (frames, fps) = next(iter(good.items()))
    stage = Usd.Stage.Open(str(out / os.path.relpath(path, root).replace(".npz", ".usd")))
    assert stage.GetTimeCodesPerSecond() == fps and stage.GetFramesPerSecond() == fps
    assert UsdGeom.GetStageUpAxis(stage) == (UsdGeom.Tokens.y if up == "y" else UsdGeom.Tokens.z)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Body/Mesh"))
    np.testing.assert_array_equal(np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), model.faces)
    points = np.array([np.array(mesh.GetPointsAttr().Get(t)) for t in range(frames)])
    expected = expected_vertices(model, path, list(range(frames)))
    if up == "y":
        expected = np.stack([expected[..., 0], expected[..., 2], -expected[..., 1]], axis=-1)
    np.testing.assert_allclose(points, expected, atol=TOLERANCE["vertices"], rtol=0)


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_mesh_per_frame(few, tmp_path, fmt):
    import trimesh
    root, good, model, out = _run(few, tmp_path, fmt)
    path, (frames, _) = next(iter(good.items()))
    folder = out / os.path.relpath(path, root).replace(".npz", f".{fmt}.d")
    files = sorted(os.listdir(folder))
    assert len(files) == frames
    mesh = trimesh.load(folder / files[-1], process=False, maintain_order=True, file_type=fmt)
    np.testing.assert_allclose(mesh.vertices, expected_vertices(model, path, [frames - 1])[0], atol=1e-5)
    np.testing.assert_array_equal(mesh.faces, model.faces)


def test_strict_stops_and_exit_status(tmp_path, few):
    root, _, _, model_path = few
    bad = tmp_path / "in"
    bad.mkdir()
    (bad / "broken.npz").write_bytes(b"PK\x03\x04")
    cmd = [sys.executable, "-m", "smplgpu", "cache", str(root), str(bad), "-o", str(tmp_path / "o"),
           "--model", str(model_path), "-q"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 1 and "FAILED" in r.stdout and "broken.npz" in r.stdout
    r = subprocess.run(cmd + ["--strict"], capture_output=True, text=True)
    assert r.returncode == 2 and "broken.npz" in r.stderr
    r = subprocess.run(cmd[:-1] + ["--format", "pc2", "--dtype", "float16"], capture_output=True, text=True)
    assert r.returncode == 2 and "float16 is for --format npy" in r.stderr


def test_kill_and_resume_gives_identical_outputs(tmp_path, model_folder):
    root = tmp_path / "corpus"
    good = write_corpus(root, 60, seed=3, max_frames=60, broken=False)
    args = [sys.executable, "-m", "smplgpu", "cache", str(root), "--model", str(model_folder),
            "--batch", "16", "-q", "--backend", "numpy"]
    subprocess.run(args + ["-o", str(tmp_path / "clean")], check=True, capture_output=True)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(args + ["-o", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifest = killed / "manifest.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if manifest.exists() and manifest.read_text().count("\n") >= 5:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the job finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = manifest.read_text().count("\n")
    assert done_before < len(good)
    subprocess.run(args + ["-o", str(killed)], check=True, capture_output=True)
    clean_files = sorted(os.path.relpath(os.path.join(d, f), tmp_path / "clean")
                         for d, _, fs in os.walk(tmp_path / "clean") for f in fs if f != "manifest.jsonl")
    killed_files = sorted(os.path.relpath(os.path.join(d, f), killed)
                          for d, _, fs in os.walk(killed) for f in fs if f != "manifest.jsonl")
    assert clean_files == killed_files  # no partial or temporary file left
    for rel in clean_files:
        assert (tmp_path / "clean" / rel).read_bytes() == (killed / rel).read_bytes(), rel


def test_two_inputs_for_one_output_are_reported(few, tmp_path):
    root, good, model, model_path = few
    path = next(iter(good))
    np.save(path.replace(".npz", ".npy"), read_motion(path).pose.astype(np.float32))
    try:
        summary = run_cache([root], CacheSettings(outdir=str(tmp_path / "o"), model=str(model_path),
                                                  progress=False))
        # inputs are taken in sorted order: the .npy claims the output first
        assert [p for p, _ in summary.failures] == [path]
        assert "already the output of" in summary.failures[0][1] and ".npy" in summary.failures[0][1]
        assert summary.sequences == len(good)
    finally:
        os.unlink(path.replace(".npz", ".npy"))


@pytest.fixture(scope="module")
def gendered_folders(tmp_path_factory):
    """SMPL male/female/neutral in one folder; SMPL-H male/female in another."""
    root = tmp_path_factory.mktemp("library")
    small = dict(n_verts=64, n_betas=10)
    for folder, joints, genders in (("smpl", 24, ("male", "female", "neutral")), ("smplh", 52, ("male", "female"))):
        (root / folder).mkdir()
        for seed, g in enumerate(genders):
            smplgpu.synthetic_model(n_joints=joints, seed=seed, **small).save_npz(
                root / folder / f"{folder.upper()}_{g.upper()}.npz")
    return root


@pytest.mark.parametrize("folder, gender, model_type, expect, other_type", [
    ("smpl", "male", "smplh", "SMPL_MALE", True),  # another type, same gender, before neutral
    ("smpl", "female", "smpl", "SMPL_FEMALE", False),
    ("smplh", "male", "smplx", "SMPLH_MALE", True),  # not the first file (female)
    ("smplh", "neutral", "smplh", "SMPLH_FEMALE", False),  # no neutral: any model of the type
])
def test_model_choice_keeps_gender(gendered_folders, folder, gender, model_type, expect, other_type):
    from smplgpu.jobs.library import ModelLibrary
    choice = ModelLibrary(gendered_folders / folder).choose(gender, model_type)
    assert choice.key == expect
    assert ("another shape space" in choice.note) == other_type


def test_stage_one_files_are_listed_as_skipped_not_failed(tmp_path, gendered_folders):
    root = tmp_path / "amass" / "subject"
    root.mkdir(parents=True)
    rng = np.random.default_rng(0)
    np.savez(root / "male_stagei.npz", betas=np.zeros(16), gender=np.array("male"))
    np.savez(root / "walk_stageii.npz", poses=rng.normal(0, 0.3, (3, 165)), trans=np.zeros((3, 3)),
             betas=np.zeros(16), gender=np.array("male"), surface_model_type=np.array("smplx"),
             mocap_frame_rate=np.array(120.0))
    for strict in (False, True):
        summary = run_cache([tmp_path / "amass"], CacheSettings(
            outdir=str(tmp_path / f"o{strict}"), model=str(gendered_folders / "smplh"), backend="numpy",
            strict=strict, progress=False))
        assert summary.ok and summary.sequences == 1 and len(summary.shape_only) == 1
        assert "SMPLH_MALE" in summary.report() and "another shape space" in summary.report()


def test_a_hand_model_never_poses_a_body(tmp_path):
    from smplgpu.jobs.library import ModelLibrary
    (tmp_path / "mano").mkdir()
    (tmp_path / "smplx").mkdir()
    smplgpu.synthetic_model(n_verts=64, n_joints=16, seed=1).save_npz(tmp_path / "mano" / "MANO_RIGHT.npz")
    smplgpu.synthetic_model(n_verts=64, n_joints=55, seed=2).save_npz(tmp_path / "smplx" / "SMPLX_NEUTRAL.npz")
    library = ModelLibrary(tmp_path)
    assert library.choose("male", "smplh").key == "smplx_SMPLX_NEUTRAL"
    assert library.choose("neutral", "mano").key == "mano_MANO_RIGHT"


@pytest.fixture(scope="module")
def one_topology_folder(tmp_path_factory):
    """Male, female and neutral SMPL-H-like models of one topology (faces, parents)."""
    d = tmp_path_factory.mktemp("family")
    first = smplgpu.synthetic_model(n_verts=300, n_joints=52, n_betas=16, seed=11)
    for gender, seed in (("male", 11), ("female", 12), ("neutral", 13)):
        model = smplgpu.synthetic_model(n_verts=300, n_joints=52, n_betas=16, seed=seed)
        dataclasses.replace(model, faces=first.faces, parents=first.parents).save_npz(
            d / f"SMPLH_{gender.upper()}.npz")
    return d


@pytest.mark.parametrize("backend, device", [p for p in BACKENDS if p[0] != "numpy"],
                         ids=[b if d is None else f"{b}-{d}" for b, d in BACKENDS if b != "numpy"])
def test_models_of_one_topology_share_an_engine_and_keep_their_bytes(
        tmp_path, one_topology_folder, backend, device, monkeypatch):
    """Frames of both genders go through one engine in shared batches; every cache holds
    the bytes an engine of its model alone computes."""
    from smplgpu.jobs import cache as cache_job
    made = []
    monkeypatch.setattr(cache_job, "Engine", lambda models, **kw: made.append(models) or smplgpu.Engine(models, **kw))
    root = tmp_path / "corpus"
    good = write_corpus(root, 6, seed=3, max_frames=30, broken=False)
    summary = run_cache([root], CacheSettings(outdir=str(tmp_path / "out"), model=str(one_topology_folder),
                                              format="npy", batch=16, backend=backend, device=device,
                                              progress=False))
    assert summary.ok and summary.sequences == len(good)
    assert [list(m) for m in made] == [["SMPLH_FEMALE", "SMPLH_MALE", "SMPLH_NEUTRAL"]]
    for path in good:
        seq = read_motion(path)
        model = smplgpu.load_model(one_topology_folder / f"SMPLH_{seq.gender.upper()}.npz")
        alone = smplgpu.Engine(model, backend=backend, device=device)
        betas = np.zeros(model.n_betas, np.float32)
        betas[:seq.betas.size] = seq.betas[:model.n_betas]
        want = alone.forward(pose_for_model(seq.pose, model.joint_names).astype(np.float32),
                             np.tile(betas, (seq.n_frames, 1)), seq.trans.astype(np.float32)).vertices
        got = np.load(tmp_path / "out" / os.path.relpath(path, root).replace(".npz", ".npy"))
        assert got.tobytes() == want.tobytes(), path


@pytest.mark.parametrize("batch", [50, 16])
def test_writer_lanes_keep_every_byte(tmp_path, model_folder, batch):
    """Outputs written by several writer threads at once (sequences spread over lanes,
    small batches so a batch spans several sequences; at 16 a sequence spans up to
    three batches and the lanes hold several batches at once) are the bytes one writer
    gives."""
    root = tmp_path / "corpus"
    write_corpus(root, 12, seed=5, max_frames=40, broken=False)
    outputs = {}
    for writers in (1, 3):
        out = tmp_path / f"writers{writers}"
        summary = run_cache([root], CacheSettings(outdir=str(out), model=str(model_folder), format="npy",
                                                  batch=batch, writers=writers, backend="numpy", progress=False))
        assert summary.ok and summary.sequences == 12, summary.report()
        outputs[writers] = {os.path.relpath(os.path.join(d, f), out): open(os.path.join(d, f), "rb").read()
                            for d, _, fs in os.walk(out) for f in fs if f != "manifest.jsonl"}
    assert outputs[1] == outputs[3]


@pytest.mark.parametrize("writers", [0, 65])
def test_writers_out_of_range_refused_by_name(few, tmp_path, writers):
    from smplgpu.jobs.errors import JobError
    with pytest.raises(JobError, match="--writers must be between 1 and 64"):
        _run(few, tmp_path, "npy", writers=writers)


def test_model_keys_differing_only_in_case_are_refused_naming_both(tmp_path):
    # topology-<key>.obj of both would be one file on macOS and Windows
    from smplgpu.jobs.library import ModelLibrary
    smplgpu.synthetic_model(n_verts=64, seed=1).save_npz(tmp_path / "Female.npz")
    smplgpu.synthetic_model(n_verts=64, seed=2).save_npz(tmp_path / "female.npz")
    with pytest.raises(ValueError, match=r"Female\.npz and female\.npz|female\.npz and Female\.npz"):
        ModelLibrary(tmp_path)
