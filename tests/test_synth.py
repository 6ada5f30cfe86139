"""`smplgpu synth`: re-projection, determinism, backends, resume after SIGKILL, loading."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import BACKENDS, SYNTH_TOLERANCE, TOLERANCE, requires_opencl
from corpus import write_corpus

import smplgpu
from smplgpu.jobs import dataset
from smplgpu.jobs.synth import SynthSettings, run_synth


def _synth(out, **kw):
    kw.setdefault("count", 300)
    kw.setdefault("shard_size", 128)
    return run_synth(SynthSettings(outdir=str(out), progress=False, **kw))


def _shard_bytes(out):
    return {f: (out / f).read_bytes() for f in sorted(os.listdir(out)) if f.startswith("shard_")}


def test_reprojection_bbox_and_loading(tmp_path):
    out = tmp_path / "d"
    _synth(out, outputs=("joints", "joints2d", "bbox", "vertices", "vertices2d"), dtype="float32")
    ds = dataset.open(out)
    assert len(ds) == 300 and len(ds.shard_files) == 3
    body = smplgpu.load_model("default")
    seen = 0
    for shard in ds:
        n = len(shard["index"])
        assert (shard["index"] == np.arange(seen, seen + n)).all() and set(shard["gender"]) == {"neutral"}
        assert shard["betas"].shape == (n, 10) and shard["pose"].shape == (n, 72)
        assert shard["joints"].shape == (n, 24, 3) and shard["joints2d"].shape == (n, 24, 2)
        cam = np.einsum("nij,nkj->nki", shard["cam_R"].astype(np.float64), shard["joints"]) + shard["cam_t"][:, None]
        assert (cam[..., 2] > 0.5).all()  # in front of the camera
        uvw = np.einsum("nij,nkj->nki", shard["cam_K"].astype(np.float64), cam)
        np.testing.assert_allclose(shard["joints2d"], uvw[..., :2] / uvw[..., 2:], atol=1e-2)
        b = shard["bbox"]
        j2 = shard["joints2d"]
        assert (b[:, None, :2] <= j2 + 1e-3).all() and (j2 <= b[:, None, 2:] + 1e-3).all()
        assert (b[:, :2] >= 0).all() and (b[:, 2:] <= 512).all()  # the body stays in view
        np.testing.assert_allclose(b[:, :2], shard["vertices2d"].min(axis=1), atol=1e-3)
        # the stored parameters reproduce the stored geometry
        ref = smplgpu.reference.forward(body, shard["pose"][:4], shard["betas"][:4], shard["trans"][:4])
        np.testing.assert_allclose(shard["vertices"][:4], ref.vertices, atol=TOLERANCE["vertices"], rtol=0)
        np.testing.assert_allclose(shard["joints"][:4], ref.joints, atol=TOLERANCE["joints"], rtol=0)
        seen += n
    assert seen == 300


def test_deterministic_and_splittable(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    _synth(a, seed=5)
    _synth(b, seed=5)
    assert _shard_bytes(a) == _shard_bytes(b)
    run_synth(SynthSettings(outdir=str(c), count=300, shard_size=128, seed=5, progress=False), shards=[2, 0])
    run_synth(SynthSettings(outdir=str(c), count=300, shard_size=128, seed=5, progress=False), shards=[1])
    assert _shard_bytes(a) == _shard_bytes(c)
    e = tmp_path / "e"  # another batch size: the same samples
    run_synth(SynthSettings(outdir=str(e), count=300, shard_size=128, seed=5, batch=50, progress=False))
    assert _shard_bytes(a) == _shard_bytes(e)
    d = tmp_path / "d"
    _synth(d, seed=6)
    assert _shard_bytes(a)["shard_00000.npz"] != _shard_bytes(d)["shard_00000.npz"]
    with pytest.raises(ValueError, match="other settings"):
        _synth(a, seed=7)


@pytest.mark.parametrize("backend", sorted({b for b, _ in BACKENDS} - {"numpy"}))
def test_backends_agree(tmp_path, backend):
    ref, other = tmp_path / "numpy", tmp_path / backend
    every = dict(count=40, seed=2, outputs=("joints", "joints2d", "bbox", "vertices", "vertices2d"))
    _synth(ref, backend="numpy", **every)
    _synth(other, backend=backend, device="cpu" if backend == "warp" else None, **every)
    px = SYNTH_TOLERANCE["pixels"]
    for x, y in zip(dataset.open(ref), dataset.open(other)):
        np.testing.assert_array_equal(x["gender"], y["gender"])
        for name in ("pose", "betas", "trans", "cam_R", "cam_t", "cam_focal", "cam_center"):
            np.testing.assert_allclose(x[name], y[name], atol=SYNTH_TOLERANCE[name], rtol=0, err_msg=name)
        np.testing.assert_allclose(x["joints"], y["joints"], atol=TOLERANCE["joints"], rtol=0)
        # pixels of the bodies' own float32 joints and meshes, which differ by TOLERANCE
        np.testing.assert_allclose(x["joints2d"], y["joints2d"], atol=10 * px)
        np.testing.assert_allclose(x["bbox"], y["bbox"], atol=10 * px)
        # float16 (the default --dtype) rounds pixels below 1024 to 0.5
        np.testing.assert_allclose(x["vertices2d"].astype(np.float32), y["vertices2d"], atol=0.5)
        np.testing.assert_allclose(x["vertices"].astype(np.float32), y["vertices"], atol=2e-3)


def test_old_format_refused_for_resume(tmp_path):
    out = tmp_path / "d"
    _synth(out, count=20, outputs=("joints",))
    manifest = out / "manifest.jsonl"
    lines = manifest.read_text().splitlines()
    old = [line.replace('"version": 3', '"version": 2') if '"settings"' in line else line for line in lines]
    assert old != lines
    manifest.write_text("\n".join(old) + "\n")
    with pytest.raises(ValueError, match="format version 2.*cannot be resumed"):
        _synth(out, count=20, outputs=("joints",))


def test_gender_mix_and_motion_corpus(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    for g, seed in (("male", 1), ("female", 2)):
        smplgpu.synthetic_model(seed=seed).save_npz(models / f"SMPL_{g.upper()}.npz")
    corpus = tmp_path / "motion"
    write_corpus(corpus, 12, seed=4, broken=True)
    out = tmp_path / "d"
    _synth(out, count=100, shard_size=100, model=str(models), motion=str(corpus))
    shard = next(iter(dataset.open(out)))
    assert set(shard["gender"]) == {"male", "female"}
    assert np.isfinite(shard["joints2d"]).all()


def test_resume_after_sigkill(tmp_path):
    args = [sys.executable, "-m", "smplgpu", "synth", "--count", "4000", "--shard-size", "200",
            "--seed", "3", "-q", "--backend", "numpy", "--outputs", "joints", "joints2d"]
    subprocess.run(args + ["-o", str(tmp_path / "clean")], check=True, capture_output=True)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(args + ["-o", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if killed.exists() and len([f for f in os.listdir(killed) if f.startswith("shard_")]) >= 3:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the job finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len([f for f in os.listdir(killed) if f.startswith("shard_")]) < 20
    subprocess.run(args + ["-o", str(killed)], check=True, capture_output=True)
    assert _shard_bytes(tmp_path / "clean") == _shard_bytes(killed)
    assert not [f for f in os.listdir(killed) if f.startswith(".tmp")]


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_gender_mix_in_one_launch_is_each_model_alone(tmp_path, backend):
    """Female and male of one topology pose in one engine (each body indexing its model):
    every sample's mesh and joints are what its own model's engine gives, bit for bit,
    and a model with fewer shape components stores zeros beyond them."""
    if backend == "opencl":
        requires_opencl()
    models = tmp_path / "models"
    models.mkdir()
    own = {"male": smplgpu.synthetic_model(n_betas=10, seed=1),
           "female": smplgpu.synthetic_model(n_betas=16, seed=1)}  # one seed: one topology
    for g, m in own.items():
        m.save_npz(models / f"SMPL_{g.upper()}.npz")
    out = tmp_path / "d"
    _synth(out, count=60, shard_size=60, model=str(models), backend=backend,
           outputs=("joints", "joints2d", "bbox", "vertices"), dtype="float32")
    _each_sample_is_its_own_models(out, own, backend)


def _each_sample_is_its_own_models(out, own, backend):
    """Shards of a female/male mix: betas as wide as the widest model drawn (16), zeros
    beyond a model's own, meshes and joints bit for bit its own model's engine's."""
    shard = next(iter(dataset.open(out)))
    assert set(shard["gender"]) == {"male", "female"} and shard["betas"].shape[1] == 16
    for g, m in own.items():
        rows = shard["gender"] == g
        betas = shard["betas"][rows]
        assert (betas[:, m.n_betas:] == 0).all()
        alone = smplgpu.Engine(m, backend=backend).forward(shard["pose"][rows], betas[:, :m.n_betas],
                                                           shard["trans"][rows])
        np.testing.assert_array_equal(shard["vertices"][rows], alone.vertices, err_msg=g)
        np.testing.assert_array_equal(shard["joints"][rows], alone.joints, err_msg=g)


def test_gender_mix_beside_a_wider_model_of_the_topology(tmp_path):
    """A model folder whose neutral (not in the mix) has more shape components than the
    mix's models: it shares their engine, yet the stored betas are as wide as the widest
    model drawn, and each sample is still its own model's, bit for bit."""
    models = tmp_path / "models"
    models.mkdir()
    own = {"male": smplgpu.synthetic_model(n_betas=10, seed=1),
           "female": smplgpu.synthetic_model(n_betas=16, seed=1)}  # one seed: one topology
    for g, m in {**own, "neutral": smplgpu.synthetic_model(n_betas=20, seed=1)}.items():
        m.save_npz(models / f"SMPL_{g.upper()}.npz")
    out = tmp_path / "d"
    summary = _synth(out, count=40, shard_size=40, model=str(models), backend="numpy",
                     outputs=("joints", "vertices"), dtype="float32")
    assert not summary.failures
    _each_sample_is_its_own_models(out, own, "numpy")


def test_shards_are_np_savez_bytes(rng):
    # synth writes shards through its own zip (closed on errors), byte for byte np.savez's
    import io

    from smplgpu.jobs.synth import save_npz
    arrays = {"joints": rng.normal(0, 1, (7, 24, 3)).astype(np.float32), "gender": np.array([0, 1, 2], np.uint8),
              "cam_focal": np.float64(5.0), "empty": np.zeros((0, 3))}
    ours, numpys = io.BytesIO(), io.BytesIO()
    save_npz(ours, arrays)
    np.savez(numpys, **arrays)
    assert ours.getvalue() == numpys.getvalue()


def test_motion_digests_are_recorded_and_reused_until_a_file_changes(tmp_path, monkeypatch):
    """synth --motion fingerprints its motion files by content; the SHA-256 of a file of
    unchanged size, mtime_ns and inode is taken from the record beside the outputs."""
    from smplgpu.jobs import fingerprint
    motion = tmp_path / "motion"
    motion.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        np.savez(motion / f"m{i}.npz", poses=rng.normal(0, 0.3, (8, 72)), trans=np.zeros((8, 3)),
                 betas=np.zeros(10), mocap_framerate=np.array(30.0))
        os.utime(motion / f"m{i}.npz", ns=(10**18, 10**18))  # long ago: no racy stat
    hashed, file_hash = [], fingerprint.file_hash
    monkeypatch.setattr(fingerprint, "file_hash", lambda p: hashed.append(p) or file_hash(p))
    kw = dict(count=10, shard_size=10, motion=str(motion), backend="numpy")
    _synth(tmp_path / "d", **kw)
    assert len(hashed) == 2 and (tmp_path / "d" / fingerprint.CONTENT_DIGESTS).exists()
    hashed.clear()
    _synth(tmp_path / "d", **kw)  # nothing changed: every digest from the record
    assert hashed == []
    np.savez(motion / "m1.npz", poses=rng.normal(0, 0.3, (8, 72)), trans=np.zeros((8, 3)),
             betas=np.zeros(10), mocap_framerate=np.array(30.0))  # same size, new content
    os.utime(motion / "m1.npz", ns=(10**18 + 1, 10**18 + 1))
    with pytest.raises(ValueError, match="other settings"):
        _synth(tmp_path / "d", **kw)
    assert [os.path.basename(p) for p in hashed] == ["m1.npz"]
