"""Past one machine: cache and synth units on a local Ray cluster of 2 CPU workers, and
on a worker process per device; outputs byte-identical to a local run; a worker killed
mid-task and a driver killed mid-run lose nothing."""
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from outputs import leftovers, tree

import smplgpu
from smplgpu.jobs.cache import CacheSettings, run_cache
from smplgpu.jobs.synth import SynthSettings, run_synth

ray = pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")


@pytest.fixture(scope="module")
def cluster():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    smplgpu.synthetic_model(n_verts=300, n_joints=52, n_betas=16, seed=4).save_npz(root / "m.npz")
    rng = np.random.default_rng(0)
    for i in range(40):
        folder = root / "in" / f"s{i % 3}"
        folder.mkdir(parents=True, exist_ok=True)
        n = 20 + i
        np.savez(folder / f"m{i}.npz", poses=rng.normal(0, 0.3, (n, 156)), trans=rng.normal(0, 0.5, (n, 3)),
                 betas=rng.normal(0, 1, 16), gender=np.array("male"), mocap_framerate=np.array(30.0))
    settings = dict(model=str(root / "m.npz"), backend="numpy", batch=16, progress=False)
    run_cache([root / "in"], CacheSettings(outdir=str(root / "clean"), **settings))
    return root, settings


def test_ray_cache_and_synth_equal_a_local_run(cluster, data, tmp_path):
    root, settings = data
    summary = run_cache([root / "in"], CacheSettings(outdir=str(tmp_path / "ray"), ray="auto", **settings))
    assert summary.ok, summary.failures
    assert summary.sequences == 40 and len(summary.workers) == 2
    assert tree(tmp_path / "ray") == tree(root / "clean")
    kw = dict(count=60, shard_size=10, backend="numpy", progress=False)
    run_synth(SynthSettings(outdir=str(tmp_path / "synth_local"), **kw))
    run_synth(SynthSettings(outdir=str(tmp_path / "synth_ray"), ray="auto", **kw))
    assert tree(tmp_path / "synth_ray") == tree(tmp_path / "synth_local")


def test_a_worker_process_per_device_equals_a_local_run(data, tmp_path):
    root, settings = data
    summary = run_cache([root / "in"], CacheSettings(outdir=str(tmp_path / "dev"), devices=("cpu", "cpu"),
                                                     **settings))
    assert summary.ok, summary.failures  # the reasons in full (a CI run once failed one input)
    assert len(summary.workers) == 2 and tree(tmp_path / "dev") == tree(root / "clean")


def test_synth_on_a_worker_process_per_device_equals_a_local_run(tmp_path):
    # 10 shards: calls of several shards each, one call short, on two workers
    kw = dict(count=95, shard_size=10, backend="numpy", progress=False)
    run_synth(SynthSettings(outdir=str(tmp_path / "local"), **kw))
    summary = run_synth(SynthSettings(outdir=str(tmp_path / "dev"), devices=("cpu", "cpu"), **kw))
    assert summary.written == 10 and summary.samples == 95 and not summary.failures
    assert tree(tmp_path / "dev") == tree(tmp_path / "local")
    assert not leftovers(tmp_path / "dev")


def _workers():
    return [p for p in psutil.process_iter(["cmdline"]) if "ray::UnitWorker" in " ".join(p.info["cmdline"] or [])]


def test_a_worker_killed_mid_task_is_redone_elsewhere(cluster, data, tmp_path):
    root, settings = data
    out = tmp_path / "killed_worker"
    killed = []

    def kill_one():
        deadline = time.time() + 60
        while time.time() < deadline and not killed:
            busy = [p for p in _workers() if ".work" in " ".join(p.info["cmdline"])]
            if busy and (out / "manifest.jsonl").exists() and b'"done"' in (out / "manifest.jsonl").read_bytes():
                busy[0].send_signal(signal.SIGKILL)
                killed.append(busy[0].pid)
            time.sleep(0.01)

    thread = threading.Thread(target=kill_one)
    thread.start()
    summary = run_cache([root / "in"], CacheSettings(outdir=str(out), ray="auto", **settings))
    thread.join()
    assert killed, "no worker was caught mid-task"
    assert summary.ok and tree(out) == tree(root / "clean") and not leftovers(out)


def _kill_mid_run_and_rerun(cli_args, out):
    """`smplgpu CLI_ARGS` SIGKILLed with its process group (workers, a cluster it started)
    once its manifest in `out` records 3 finished units, then run again to the end."""
    args = [sys.executable, "-m", "smplgpu", *cli_args]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if (out / "manifest.jsonl").exists() and (out / "manifest.jsonl").read_bytes().count(b'"done"') >= 3:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the driver finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    r = subprocess.run(args, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_a_driver_killed_mid_run_resumes_to_identical_outputs(data, tmp_path):
    root, settings = data
    out = tmp_path / "killed_driver"
    _kill_mid_run_and_rerun(["cache", str(root / "in"), "-o", str(out), "--model", settings["model"],
                             "--backend", "numpy", "--batch", "16", "-q", "--ray", "local"], out)
    assert tree(out) == tree(root / "clean") and not leftovers(out)


def test_synth_on_workers_killed_mid_run_resumes_to_identical_outputs(tmp_path):
    # shards in flight on two worker processes, several a call, when the driver dies
    kw = dict(count=400, shard_size=10, backend="numpy", outputs=("joints", "vertices"), progress=False)
    run_synth(SynthSettings(outdir=str(tmp_path / "clean"), **kw))
    out = tmp_path / "killed"
    _kill_mid_run_and_rerun(["synth", "-o", str(out), "--count", "400", "--shard-size", "10", "--outputs",
                             "joints", "vertices", "--backend", "numpy", "-q", "--devices", "cpu,cpu"], out)
    assert tree(out) == tree(tmp_path / "clean") and not leftovers(out)


def test_a_workers_strict_failure_is_the_jobs_one_line_error(cluster, data, tmp_path):
    from smplgpu.jobs.errors import JobError
    root, settings = data
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "bad.npz").write_bytes(b"PK not a zip")
    np.savez(tmp_path / "in" / "good.npz", poses=np.zeros((3, 156)), trans=np.zeros((3, 3)))
    with pytest.raises(JobError) as raised:
        run_cache([tmp_path / "in"], CacheSettings(outdir=str(tmp_path / "o"), ray="auto", strict=True, **settings))
    assert type(raised.value) is JobError and "bad.npz" in str(raised.value)
    assert "Traceback" not in str(raised.value) and len(str(raised.value).splitlines()) == 1


@pytest.mark.parametrize("devices, backend", [(("all",), "warp"), (("cuda:0", "CUDA:1"), "warp"),
                                              (("opencl:0:0", "opencl:1:0"), "opencl"),
                                              (("cpu", "cpu"), None), (("cuda:0", "opencl:0:0"), None)])
def test_devices_name_their_backend_where_they_can(devices, backend):
    """--devices with --backend auto: CUDA devices are Warp's, opencl:P:D OpenCL's; cpu
    (Warp's or NumPy's) and mixed lists need --backend."""
    from smplgpu.jobs.distributed import backend_of_devices
    from smplgpu.jobs.errors import JobError
    if backend is None:
        with pytest.raises(JobError, match="needs --backend"):
            backend_of_devices(devices)
    else:
        assert backend_of_devices(devices) == backend
