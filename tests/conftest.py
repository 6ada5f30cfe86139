"""Shared fixtures. Tolerances for every backend against the float64 reference live here."""
import importlib.util
import os

import numpy as np
import pytest

import smplgpu

# float32 kernels against the float64 reference, in metres (vertices, joints) and
# unitless (transform entries). About 1e-5 m is float32 rounding through the chain.
TOLERANCE = {"vertices": 2e-5, "joints": 1e-5, "transforms": 1e-5}
# The fast precision modes' GEMM operands are rounded to 11 (fp16) or 8 (bf16)
# significant bits; on Warp CPU with random poses and betas ~N(0, 1.5) the vertices
# came within 1.1e-4 m (fp16) and 7.2e-4 m (bf16) of the reference; tf32 rounds as
# fp16 does (11 bits) on CUDA and computes in fp32 on the CPU. fp32 mode is held to
# TOLERANCE. Each mode's measured error on CUDA is in bench/RESULTS.md.
MODE_VERTEX_TOLERANCE = {"fp32": TOLERANCE["vertices"], "tf32": 5e-4, "fp16": 5e-4, "bf16": 3e-3}
# synth's float32 sampling (kernels/synth.cl, warp_synth.py) against its float64
# specification (smplgpu.synth_sampling) from the same generator words: radians (pose,
# cam_R), unitless (betas), metres (trans, cam_t), pixels (focal, principal point, 2D
# points and boxes of an image of 640 px). Measured on PoCL and Warp CPU: 5e-7 rad,
# 1e-6, 6e-8 m, 2e-6 m, 1e-4 px.
SYNTH_TOLERANCE = {"pose": 5e-6, "betas": 1e-5, "trans": 1e-6, "cam_R": 5e-6, "cam_t": 2e-5,
                   "cam_focal": 1e-3, "cam_center": 1e-3, "pixels": 2e-3}
# float32 against another float32 implementation (smplx): both sides round.
PEER_TOLERANCE = {key: 2 * tol for key, tol in TOLERANCE.items()}
# smplgpu.fit on a float32 backend against the NumPy float64 fit of the same inputs (or
# a float32 fit in chunks against one in one chunk), in metres: the fitted meshes (posed
# by the reference) and the reported per-frame errors. Each Gauss-Newton step starts from
# the last one's float32 rounding, so fits agree to about a hundred times float32's
# rounding of a metre: worst seen over fresh seeds 1.4e-5 m (markers, Warp CPU) and
# 9.5e-6 m (chunks, OpenCL); 5e-5 m is still 1/20 of the fit's own 1 mm target.
FIT_TOLERANCE = {"mesh": 5e-5, "error": 1e-6}
# smplgpu.train's model step on a float64 device data term (training_warp.WarpData, Warp
# CPU) against the NumPy one. "map": the data term's products on unit-sized random inputs,
# relative to the largest entry of each output: both round float64 in another order
# (measured within 2e-15; sums of a few hundred terms). "adjoint": |<A x, r> − <x, Aᵀ r>|
# over |A x|·|r|. "held_out_mm": a whole small training's held-out mean error (mm), where
# the conjugate gradients carry the rounding along (measured 1.1e-6 mm apart at 671
# vertices, 200 registrations, 2 iterations).
TRAIN_TOLERANCE = {"map": 1e-12, "adjoint": 1e-12, "held_out_mm": 1e-3}


def opencl_unavailable():
    """Why the OpenCL backend cannot run here (None when its default device compiles
    kernels): no pyopencl, no platform, or none that builds (PoCL on a CPU its LLVM does
    not know)."""
    if not importlib.util.find_spec("pyopencl"):
        return "pyopencl is not installed"
    try:
        import pyopencl as cl

        from smplgpu.backends.opencl_device import find_device
    except (ImportError, OSError) as e:  # no ICD loader
        return str(e)
    try:
        find_device(None)
    except (RuntimeError, cl.Error) as e:  # no platform, or no device that builds
        return str(e)
    return None


def requires_opencl():
    """Skip the calling test, with the reason, unless the OpenCL backend runs here."""
    why = opencl_unavailable()
    if why is not None:
        pytest.skip(f"OpenCL backend unavailable: {why}")


def available_backends():
    """(backend, device) pairs that can run on this machine."""
    pairs = [("numpy", None)]
    if importlib.util.find_spec("warp"):
        import warp as wp
        wp.init()
        pairs.append(("warp", "cpu"))
        pairs += [("warp", f"cuda:{i}") for i in range(wp.get_cuda_device_count())]
    if opencl_unavailable() is None:
        pairs.append(("opencl", None))
    return pairs


BACKENDS = available_backends()


@pytest.fixture(scope="session")
def smpl_model():
    return smplgpu.synthetic_model(seed=0)


@pytest.fixture(scope="session")
def small_model():
    return smplgpu.synthetic_model(n_verts=60, n_joints=5, n_betas=4, seed=3)


_engines = {}


@pytest.fixture(params=BACKENDS, ids=lambda p: p[0] if p[1] is None else f"{p[0]}-{p[1]}")
def engine(request, smpl_model):
    """One engine per backend and device for the whole session (uploads once)."""
    key = request.param
    if key not in _engines:
        _engines[key] = smplgpu.Engine(smpl_model, backend=key[0], device=key[1])
    return _engines[key]


def assert_matches_reference(out, ref):
    """Every output within TOLERANCE of the reference's; vertices None in `ref` (forward
    kinematics) must be None in `out`."""
    for key, tol in TOLERANCE.items():
        if getattr(ref, key) is None:
            assert getattr(out, key) is None, key
            continue
        np.testing.assert_allclose(np.asarray(getattr(out, key)), getattr(ref, key),
                                   rtol=0, atol=tol, err_msg=key)


@pytest.fixture
def rng(request):
    # fresh random inputs every run; the seed is printed on failure, SMPLGPU_TEST_SEED replays one
    seed = int(os.environ.get("SMPLGPU_TEST_SEED", np.random.SeedSequence().entropy % 2**32))
    request.node.user_properties.append(("seed", seed))
    print(f"random seed {seed}")
    return np.random.default_rng(seed)


def run_cli(capsys, *args):
    """(exit status, stdout + stderr) of the command line run in this process."""
    from smplgpu.cli import main
    capsys.readouterr()
    rc = main([str(a) for a in args])
    captured = capsys.readouterr()
    return rc, captured.out + captured.err
