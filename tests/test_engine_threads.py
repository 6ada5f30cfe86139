"""An Engine called from several threads at once gives every call the result it gives
alone (issue 30 item 8: threads on one Warp CPU engine crashed the interpreter). The
threads run in a child process, so a crash fails the test instead of ending the suite."""
import subprocess
import sys

import pytest
from conftest import BACKENDS

THREADS = """
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import smplgpu

backend, device = sys.argv[1], (None if sys.argv[2] == "-" else sys.argv[2])
model = smplgpu.synthetic_model(n_verts=300, n_joints=8, n_betas=6, seed=1)
engine = smplgpu.Engine(model, backend=backend, device=device)
rng = np.random.default_rng(0)
# more batch sizes than an engine keeps workspaces for, so calls evict each other's
calls = []
for i, batch in enumerate([1, 3, 6, 2, 5, 4, 7, 1, 3, 6, 2, 5]):
    pose = rng.normal(0, 0.4, (batch, 3 * model.n_joints)).astype(np.float32)
    betas = rng.normal(0, 1, (batch, model.n_betas)).astype(np.float32)
    trans = rng.normal(0, 1, (batch, 3)).astype(np.float32)
    calls.append((("forward", "submit", "forward_kinematics")[i % 3], pose, betas, trans))


def run(call):
    kind, pose, betas, trans = call
    if kind == "submit":
        out = engine.submit(pose, betas, trans).result()
    else:
        out = getattr(engine, kind)(pose, betas, trans)
    return [a for a in (out.vertices, out.joints, out.transforms) if a is not None]


alone = [run(c) for c in calls]
with ThreadPoolExecutor(max_workers=6) as pool:
    together = list(pool.map(run, calls * 4))
for i, got in enumerate(together):
    for a, b in zip(got, alone[i % len(calls)]):
        np.testing.assert_array_equal(a, b)
print("ok", len(together))
"""


@pytest.mark.parametrize("backend,device", BACKENDS, ids=lambda p: str(p))
def test_threads_sharing_an_engine_get_what_each_call_gets_alone(backend, device):
    run = subprocess.run([sys.executable, "-c", THREADS, backend, device or "-"], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, f"exit {run.returncode}: {run.stderr[-3000:]}"
    assert run.stdout.split()[-2:] == ["ok", "48"]
