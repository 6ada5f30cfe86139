"""Time to first result on a fresh machine: from `import smplgpu` to the first posed batch
(synchronised), in a new process with an empty Warp kernel cache, with the kernels the
package ships compiled ahead (smplgpu/aot.py) and with them turned off (compiling as a
user without them would). Writes JSON rows.

    python bench/first_batch.py --json bench/out/first_batch.json      # on a GPU
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = """
import time
t0 = time.perf_counter()
import numpy as np, smplgpu
t_import = time.perf_counter()
engine = smplgpu.Engine(smplgpu.synthetic_model(), backend="warp", device="{device}")
out = engine.forward(np.zeros((1, 72), np.float32))
assert np.isfinite(out.vertices).all()
t_done = time.perf_counter()
import json; print(json.dumps({{"import_s": t_import - t0, "first_batch_s": t_done - t0}}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--json")
    ap.add_argument("--shipped-only", action="store_true",
                    help="skip the run without the shipped kernels (it compiles them: minutes)")
    args = ap.parse_args(argv)
    rows = []
    for shipped in (True,) if args.shipped_only else (True, False):
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "WARP_CACHE_PATH": cache}
            env.pop("SMPLGPU_NO_AOT", None)
            if not shipped:
                env["SMPLGPU_NO_AOT"] = "1"
            run = subprocess.run([sys.executable, "-c", CHILD.format(device=args.device)], env=env,
                                 capture_output=True, text=True)
            if run.returncode:
                print(run.stderr[-2000:], file=sys.stderr)
                continue
            row = {"shipped_kernels": shipped, "device": args.device, **json.loads(run.stdout.strip().splitlines()[-1])}
            rows.append(row)
            print(f"shipped kernels {'on ' if shipped else 'off'}: import {row['import_s']:.2f} s, "
                  f"first posed batch {row['first_batch_s']:.2f} s after import began", flush=True)
    if args.json:
        from smplgpu.benchmark import write_json
        write_json(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
