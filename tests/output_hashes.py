"""The bytes of every job's outputs on fixed inputs: demo (caches in every format and the
pictures), synth, fit and train, on the NumPy backend (and Warp's CPU device where named).

`python tests/output_hashes.py OUT.json` records them with the machine and versions that
made them; tests/test_output_bytes.py holds a later tree to the recorded file. Manifests
and locks are left out: they hold job ids, times and paths.
"""

import hashlib
import json
import os
import platform
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

LEFT_OUT = ("manifest.jsonl", ".smplgpu-locks")


def machine() -> dict:
    """What floating-point bytes depend on beyond the code: CPU and library versions."""
    import warp

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "python": platform.python_version(), "numpy": np.__version__, "warp": warp.__version__}


def folder_hashes(root: str) -> dict:
    out = {}
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d not in LEFT_OUT)
        for name in sorted(files):
            if name in LEFT_OUT:
                continue
            path = os.path.join(folder, name)
            with open(path, "rb") as f:
                data = f.read()
            if name.endswith(".report.json"):
                data = _without_timings(json.loads(data))
            out[os.path.relpath(path, root)] = hashlib.sha256(data).hexdigest()
    return out


def _without_timings(report) -> bytes:
    """A training report without its wall-clock fields (seconds*), which differ every run."""
    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if not k.startswith("seconds")}
        if isinstance(value, list):
            return [strip(v) for v in value]
        return value
    return json.dumps(strip(report), sort_keys=True).encode()


def _training_caches(work: str) -> list:
    import training_data  # a test helper, beside this file

    import smplgpu

    base = training_data.subset_model(smplgpu.load_model("default"), 300, seed=0)
    truth = training_data.ground_truth(base, seed=1)
    truth.save_npz(os.path.join(work, "truth.npz"))
    verts, subjects, *_ = training_data.pose_set(truth, 2, 4, seed=9)
    paths = []
    for s in range(2):
        path = os.path.join(work, f"subject{s}.npy")
        np.save(path, verts[subjects == s].astype(np.float32))
        paths.append(path)
    return paths


def produce(work: str) -> dict:
    """Runs every job into `work` and returns {job/relative path: sha256}."""
    from smplgpu import cli

    def run(*argv):
        rc = cli.main([str(a) for a in argv])
        if rc != 0:
            raise RuntimeError(f"smplgpu {' '.join(map(str, argv))} exited {rc}")

    demo = os.path.join(work, "demo")
    run("demo", "-o", demo, "--backend", "numpy", "-q")
    motions = os.path.join(demo, "motion")
    run("cache", motions, "-o", os.path.join(work, "cache_warp"), "--backend", "warp", "--device", "cpu",
        "--format", "npy", "-q")
    run("synth", "-o", os.path.join(work, "synth"), "--count", "40", "--shard-size", "16", "--seed", "3",
        "--backend", "numpy", "--outputs", "joints", "joints2d", "bbox", "vertices", "vertices2d", "-q")
    run("fit", os.path.join(demo, "caches", "pc2"), os.path.join(demo, "caches", "obj"),
        "-o", os.path.join(work, "fit"), "--backend", "numpy", "--iterations", "1", "-q")
    train = os.path.join(work, "train")
    os.makedirs(train)
    paths = _training_caches(train)
    run("train", *paths, "-o", os.path.join(train, "out", "model.npz"), "--init", os.path.join(train, "truth.npz"),
        "--degrade", "--iterations", "1", "--betas", "1", "--fit-iterations", "1", "--backend", "numpy", "-q",
        "--pictures", os.path.join(train, "out", "pics"))
    hashes = {}
    for job in ("demo", "cache_warp", "synth", "fit", "train/out"):
        for rel, digest in folder_hashes(os.path.join(work, job)).items():
            hashes[f"{job}/{rel}"] = digest
    return hashes


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as work:
        record = {"machine": machine(), "hashes": produce(work)}
    with open(sys.argv[1], "w") as f:
        json.dump(record, f, indent=1, sort_keys=True)
    print(f"{len(record['hashes'])} outputs hashed into {sys.argv[1]}")
