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


def test_transforms_and_joints_match_smplx_A(engine, smplx_model, rng):
    """Our skinning transforms are smplx's `A` (lbs.batch_rigid_transform: the world
    transforms with the rest pose removed), 3×4 of its 4×4."""
    from smplx.lbs import (
        batch_rigid_transform,
        batch_rodrigues,
        blend_shapes,
        vertices2joints,
    )
    b = 3
    pose = rng.normal(0, 1, (b, 72)).astype(np.float32)
    betas = rng.normal(0, 1, (b, 10)).astype(np.float32)
    with torch.no_grad():
        v_shaped = smplx_model.v_template + blend_shapes(torch.from_numpy(betas), smplx_model.shapedirs)
        rest_joints = vertices2joints(smplx_model.J_regressor, v_shaped)
        rot = batch_rodrigues(torch.from_numpy(pose).view(-1, 3)).view(b, -1, 3, 3)
        posed_joints, A = batch_rigid_transform(rot, rest_joints, smplx_model.parents)
    out = engine.forward_kinematics(pose, betas)
    np.testing.assert_allclose(out.transforms, A[:, :, :3].numpy(),
                               atol=PEER_TOLERANCE["transforms"], rtol=0)
    np.testing.assert_allclose(out.joints, posed_joints.numpy(), atol=PEER_TOLERANCE["joints"], rtol=0)
