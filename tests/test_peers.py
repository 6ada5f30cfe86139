"""The PyTorch peers of the forward benchmark (smplgpu.benchmark) compute the same bodies as the reference,
and the benchmark's rows and pictures come out whole."""
import json

import numpy as np
import pytest
from conftest import PEER_TOLERANCE

from smplgpu import benchmark, reference
from smplgpu.cli import main

pytest.importorskip("torch")


@pytest.mark.parametrize("peer", ["torch-gemm", "smplfitter", "smplx"])
def test_peers_match_the_reference(smpl_model, rng, peer):
    if peer == "smplfitter":
        pytest.importorskip("smplfitter")
        runner = benchmark.SmplfitterRunner(smpl_model, "cpu")
    elif peer == "smplx":
        pytest.importorskip("smplx")
        runner = benchmark.SmplxRunner(smpl_model, "cpu")
    else:
        runner = benchmark.TorchGemmRunner(smpl_model, "cpu")
    pose = rng.normal(0, 0.8, (5, 72)).astype(np.float32)
    pose[0, 3:6] = 0  # an exactly zero rotation takes the series branch
    betas = rng.normal(0, 1, (5, smpl_model.n_betas)).astype(np.float32)
    trans = rng.normal(0, 1, (5, 3)).astype(np.float32)
    expected = reference.forward(smpl_model, pose, betas, trans).vertices
    np.testing.assert_allclose(runner.vertices(pose, betas, trans), expected,
                               atol=PEER_TOLERANCE["vertices"], rtol=0)


def test_torch_gemm_refuses_an_unknown_mode(smpl_model):
    with pytest.raises(ValueError, match="precision must be one of"):
        benchmark.TorchGemmRunner(smpl_model, "cpu", precision="bf16")


def test_bench_rows_and_roofline(tmp_path, capsys):
    out = tmp_path / "rows.json"
    assert main(["bench", "--backend", "numpy", "--batch", "1,2", "--min-time", "0",
                 "--json", str(out), "--plot", str(tmp_path / "f.png")]) == 0
    rows = json.loads(out.read_text())
    labels = {r["label"] for r in rows}
    assert {"numpy", "torch-gemm-cpu"} <= labels
    assert all(r["max_error_m"] < 1e-4 and r["blend_flops_per_s"] > 0 for r in rows)
    assert (tmp_path / "f.png").stat().st_size > 0
    # a card of known peaks gets the roofline beside the plot
    for r in rows:
        r.update(device_name="NVIDIA H100 80GB HBM3", copy_bandwidth_bytes_per_s=3e12,
                 arithmetic_peak_flops_per_s=benchmark.arithmetic_peak("NVIDIA H100 80GB HBM3", "fp32"))
    benchmark.plot(rows, tmp_path / "g.png")
    assert (tmp_path / "g_roofline.png").stat().st_size > 0


def test_bench_modes_are_checked(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "--precision", "fp32,fp8"])
    assert "fp8" in capsys.readouterr().err
