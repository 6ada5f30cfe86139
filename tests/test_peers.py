"""The PyTorch peers of the forward benchmark (smplgpu.benchmark) compute the same bodies as the reference,
and the benchmark's rows and pictures come out whole."""
import json

import numpy as np
import pytest
from conftest import MODE_VERTEX_TOLERANCE, PEER_TOLERANCE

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
        benchmark.TorchGemmRunner(smpl_model, "cpu", precision="fp8")


@pytest.mark.parametrize("precision", ["fp16", "bf16"])
def test_torch_gemm_half_modes_match_ours(smpl_model, rng, precision):
    """The peer's half-operand modes (compared with ours of the same name) stay within
    the error our mode of that name is allowed."""
    runner = benchmark.TorchGemmRunner(smpl_model, "cpu", precision=precision)
    pose = rng.normal(0, 0.8, (3, 72)).astype(np.float32)
    betas = rng.normal(0, 1, (3, smpl_model.n_betas)).astype(np.float32)
    trans = rng.uniform(-2, 2, (3, 3)).astype(np.float32)
    expected = reference.forward(smpl_model, pose, betas, trans).vertices
    error = np.abs(runner.vertices(pose, betas, trans) - expected).max()
    # the half rounding shows (so the mode is not fp32 under another name), within bounds
    assert 1e-6 < error <= MODE_VERTEX_TOLERANCE[precision], error


def test_graph_rows_only_for_small_batches(smpl_model):
    """CUDA-graph peers are timed only where launches dominate; compiling is lazy, so the
    runner can be made on the CPU."""
    runner = benchmark.TorchGemmRunner(smpl_model, "cpu", compile=True, graphs=True)
    assert runner.max_batch == benchmark.GRAPH_BATCH_LIMIT and "-graphs-" in runner.label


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
