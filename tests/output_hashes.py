"""The bytes of every job's outputs on fixed inputs: demo (caches in every format and the
pictures), synth, fit and train, on the NumPy backend (and Warp's CPU device where named).

`python tests/output_hashes.py OUT.json` records them with the machine and versions that
made them; tests/test_output_bytes.py holds a later tree to the recorded file. Manifests
and a job's other bookkeeping are left out: they hold job ids, times and paths. Besides each file's hash,
"exact" holds the hashes of what no floating-point arithmetic makes: the topology and
faces files, and each integer, boolean or string array of an .npz (faces, kintree,
joint names, genders, ids...), so another machine can still be held to those.
"""

import hashlib
import json
import os
import platform
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

def left_out(name: str) -> bool:
    """A job's own bookkeeping, never an output: the manifest, and the locks, temporaries
    and records under the reserved ".smplgpu" prefix (job ids, times and paths)."""
    return name == "manifest.jsonl" or name.startswith(".smplgpu")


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


# files copied from the model, never computed: the same bytes on every machine
EXACT_FILES = ("topology-", "faces-")


def exact_hashes(path: str) -> dict:
    """{name: sha256} of the parts of the file at `path` that floating point cannot
    change: the whole file for topology and faces files, each non-float array of an
    .npz (named "path:key"); {} for anything else."""
    name = os.path.basename(path)
    if name.startswith(EXACT_FILES):
        with open(path, "rb") as f:
            return {"": hashlib.sha256(f.read()).hexdigest()}
    if not name.endswith(".npz"):
        return {}
    out = {}
    with np.load(path, allow_pickle=False) as npz:
        for key in sorted(npz.files):
            value = npz[key]
            if value.dtype.kind in "biuSU":
                out[f":{key}"] = hashlib.sha256(repr((value.dtype.str, value.shape)).encode()
                                                + value.tobytes()).hexdigest()
    return out


def outputs(root: str):
    """(relative path, path) of every output under `root`, manifests and locks left out."""
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if not left_out(d))
        for name in sorted(files):
            if not left_out(name):
                path = os.path.join(folder, name)
                yield os.path.relpath(path, root), path


def folder_hashes(root: str) -> dict:
    out = {}
    for rel, path in outputs(root):
        with open(path, "rb") as f:
            data = f.read()
        if rel.endswith(".report.json"):
            data = _without_timings(json.loads(data))
        out[rel] = hashlib.sha256(data).hexdigest()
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


# each job's output folder; what the NumPy backend did not compute: cache_warp (Warp's CPU device)
JOBS = ("demo", "cache_warp", "synth", "fit", "train/out")
WARP_JOBS = ("cache_warp/",)


def produce(work: str) -> dict:
    """Runs every job into `work`: {"hashes": {job/relative path: sha256}, "exact":
    {job/relative path[:array]: sha256} (see exact_hashes)}."""
    from smplgpu import cli

    def run(*argv, expect=0):
        rc = cli.main([str(a) for a in argv])
        if rc != expect:
            raise RuntimeError(f"smplgpu {' '.join(map(str, argv))} exited {rc}, not {expect}")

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
        "--pictures", os.path.join(train, "out", "pics"), expect=1)
    # expect=1: on this tiny set (2 subjects × 4 poses) the one alternation raises the
    # held-out error, so train rejects it, writes the initial model and exits 1 (issue #28)
    hashes, exact = {}, {}
    for job in JOBS:
        for rel, digest in folder_hashes(os.path.join(work, job)).items():
            hashes[f"{job}/{rel}"] = digest
        for rel, path in outputs(os.path.join(work, job)):
            exact.update({f"{job}/{rel}{part}": digest for part, digest in exact_hashes(path).items()})
    return {"hashes": hashes, "exact": exact}


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as work:
        record = {"machine": machine(), **produce(work)}
    with open(sys.argv[1], "w") as f:
        json.dump(record, f, indent=1, sort_keys=True)
    print(f"{len(record['hashes'])} outputs hashed into {sys.argv[1]}")
