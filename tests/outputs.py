"""What a job left in its output folder, for comparing runs."""
import os


def tree(root):
    """{relative path: bytes} of the files a user sees (not the manifest or locks)."""
    out = {}
    for d, dirs, files in os.walk(root):
        dirs[:] = [x for x in dirs if x != ".smplgpu-locks"]
        for f in files:
            if f != "manifest.jsonl":
                with open(os.path.join(d, f), "rb") as fh:
                    out[os.path.relpath(os.path.join(d, f), root)] = fh.read()
    return out


def leftovers(root):
    """Temporaries left anywhere under `root`."""
    return [os.path.join(d, f) for d, ds, fs in os.walk(root) for f in fs + ds if f.startswith(".smplgpu-tmp")]
