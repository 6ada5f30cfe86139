"""A trained model loads in smplx by path (issue 26 item 5): `smplgpu train` writes the
published SMPL .pkl layout beside its .npz, named SMPL_<GENDER>.pkl (what
`smplx.create` looks for in a folder and takes the model type from), or at `-o` where
that names a .pkl; smplx's `SMPL` class reads pickles only."""
import numpy as np
import pytest
import training_data
from conftest import PEER_TOLERANCE

import smplgpu
from smplgpu import cli, reference, training
from smplgpu.training import trainer

torch = pytest.importorskip("torch")
smplx = pytest.importorskip("smplx")


@pytest.fixture(scope="module")
def registrations(tmp_path_factory):
    """(folder, init .npz, two subjects' registration .npy) of a small known model."""
    folder = tmp_path_factory.mktemp("registrations")
    truth = training_data.ground_truth(training_data.subset_model(smplgpu.load_model("default"), 300), seed=1)
    truth.save_npz(folder / "truth.npz")
    verts, subjects, *_ = training_data.pose_set(truth, 2, 3, seed=9)
    paths = []
    for s in range(2):
        paths.append(folder / f"s{s}.npy")
        np.save(paths[-1], verts[subjects == s].astype(np.float32))
    return folder, folder / "truth.npz", paths


def _train_returning(monkeypatch, model):
    """Training stood in for by one that returns `model` (an SMPL-sized model: smplx
    selects extra joints by SMPL's vertex ids), so only the command's writes are tested."""
    def fake(verts, subjects, init, **kwargs):
        return trainer.TrainResult(model=model, report={"iterations": [{"rms_mm": 1.0}]},
                                   templates=None, joints=None, subjects=None)
    for module in (training, trainer):
        monkeypatch.setattr(module, "train", fake)


def _smplx_vertices(body, pose, betas, trans):
    f = lambda a: torch.from_numpy(a.astype(np.float32))  # noqa: E731
    with torch.no_grad():
        return body(global_orient=f(pose[:, :3]), body_pose=f(pose[:, 3:]), betas=f(betas),
                    transl=f(trans)).vertices.numpy()


@pytest.mark.parametrize("gender", ["female", "male", "neutral"])
def test_trained_model_loads_in_smplx_by_folder_and_by_path(registrations, monkeypatch, tmp_path, rng, gender):
    _, init, paths = registrations
    model = smplgpu.synthetic_model(seed=int(rng.integers(1 << 30)))
    _train_returning(monkeypatch, model)
    out = tmp_path / "models" / "smpl" / "trained.npz"  # smplx.create(folder) reads folder/smpl/
    out.parent.mkdir(parents=True)
    assert cli.main(["train", *map(str, paths), "--init", str(init), "-o", str(out), "--gender", gender, "-q"]) == 0
    pkl = out.parent / f"SMPL_{gender.upper()}.pkl"
    assert sorted(p.name for p in out.parent.iterdir()) == sorted([out.name, pkl.name, "trained.report.json"])
    pose = rng.normal(0, 0.4, (3, 72))
    betas = rng.normal(0, 1, (3, 10))
    trans = rng.normal(0, 0.5, (3, 3))
    expected = reference.forward(model, pose, betas, trans).vertices
    for body in (smplx.create(str(tmp_path / "models"), model_type="smpl", gender=gender),
                 smplx.SMPL(model_path=str(pkl)), smplx.create(str(pkl))):
        np.testing.assert_allclose(_smplx_vertices(body, pose, betas, trans), expected,
                                   atol=PEER_TOLERANCE["vertices"], rtol=0)


def test_output_naming_a_pkl_writes_it_and_the_npz_beside_it(registrations, tmp_path):
    """A real (small) training: -o trained.pkl writes that pickle and trained.npz, one
    model, which smplx constructs from the pickle."""
    _, init, paths = registrations
    out = tmp_path / "trained.pkl"
    assert cli.main(["train", *map(str, paths), "--init", str(init), "-o", str(out), "-q", "--iterations", "1",
                     "--betas", "1", "--fit-iterations", "1"]) in (0, 1)  # 1: no step improved on --init
    from_pkl, from_npz = smplgpu.load_model(out), smplgpu.load_model(tmp_path / "trained.npz")
    assert not (tmp_path / "SMPL_NEUTRAL.pkl").exists()
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "parents", "faces"):
        np.testing.assert_array_equal(getattr(from_pkl, key), getattr(from_npz, key), err_msg=key)
    assert smplx.SMPL(model_path=str(out), num_betas=from_npz.n_betas).v_template.shape == (from_npz.n_verts, 3)


def test_the_pickle_is_an_output_never_an_input(registrations, monkeypatch, capsys):
    """--init SMPL_NEUTRAL.pkl (a user's own licensed model) beside -o: the pickle train
    would write is that input; refused before any work."""
    folder, _, paths = registrations
    init = folder / "SMPL_NEUTRAL.pkl"
    training.files.write_model_pickle(smplgpu.load_model(folder / "truth.npz"), init)
    before = init.read_bytes()
    _train_returning(monkeypatch, None)
    assert cli.main(["train", *map(str, paths), "--init", str(init), "-o", str(folder / "trained.npz"), "-q"]) == 2
    assert "is the input --init" in capsys.readouterr().err
    assert init.read_bytes() == before
