"""The same model through smplx (the PyTorch standard) agrees with every backend."""
import numpy as np
import pytest
from conftest import PEER_TOLERANCE

torch = pytest.importorskip("torch")
smplx = pytest.importorskip("smplx")


class _DataStruct:
    def __init__(self, npz):
        with np.load(npz) as data:
            self.__dict__.update({k: data[k] for k in data.files})


@pytest.fixture(scope="module")
def smplx_model(smpl_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("smplx") / "SMPL_NEUTRAL.npz"
    smpl_model.save_npz(path)
    return smplx.SMPL(model_path=str(path.parent), data_struct=_DataStruct(path), num_betas=10)


def test_engine_matches_smplx(engine, smplx_model, rng):
    b = 4
    pose = rng.normal(0, 1, (b, 72)).astype(np.float32)
    betas = rng.normal(0, 1, (b, 10)).astype(np.float32)
    trans = rng.normal(0, 1, (b, 3)).astype(np.float32)
    with torch.no_grad():
        ref = smplx_model(global_orient=torch.from_numpy(pose[:, :3]),
                          body_pose=torch.from_numpy(pose[:, 3:]), betas=torch.from_numpy(betas),
                          transl=torch.from_numpy(trans))
    out = engine.forward(pose, betas, trans)
    np.testing.assert_allclose(out.vertices, ref.vertices.numpy(), atol=PEER_TOLERANCE["vertices"], rtol=0)
    np.testing.assert_allclose(out.joints, ref.joints[:, :24].numpy(), atol=PEER_TOLERANCE["joints"], rtol=0)
