"""Forward-pass throughput against batch size: every available backend and smplx,
same model and inputs, same process. Writes JSON rows and a PNG plot.

    python bench/forward.py --json bench/out/forward.json --plot bench/out/forward.png
    python bench/forward.py --replot bench/out/forward.json --plot forward.png
"""
import argparse
import json
import sys

from smplgpu import benchmark
from smplgpu.cli import main

if __name__ == "__main__":
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--replot")
    pre.add_argument("--plot")
    known, rest = pre.parse_known_args()
    if known.replot:
        with open(known.replot) as f:
            rows = json.load(f)
        benchmark.plot(rows, known.plot or known.replot.replace(".json", ".png"))
        print(benchmark.table(rows))
        sys.exit(0)
    sys.exit(main(["bench", *sys.argv[1:]]))
