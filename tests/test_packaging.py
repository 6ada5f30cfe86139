"""The package as installed: what `import smplgpu` exposes, public NumPy only, and the
declared dependency floors against what is installed."""
import importlib.metadata
import io
import pathlib
import re
import subprocess
import sys
import tokenize

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_dataset_module_is_reachable_from_the_package(tmp_path):
    """The README's `import smplgpu; smplgpu.dataset.open(d)`, in a fresh interpreter
    (in this one another test may have imported smplgpu.dataset already). On a folder
    that is no dataset it gets as far as the dataset's own ValueError."""
    code = ("import sys, smplgpu\n"
            "try:\n"
            "    smplgpu.dataset.open(sys.argv[1])\n"
            "except ValueError as e:\n"
            "    print('ValueError', e)\n")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"ValueError {tmp_path}")
    assert "dataset" in __import__("smplgpu").__all__


def _private_numpy_uses(path):
    """(line, text) of each `np._x` / `numpy._x` attribute in code (strings and comments,
    such as the module names a pickle may reference, are not uses)."""
    tokens = [t for t in tokenize.generate_tokens(io.StringIO(path.read_text()).readline)
              if t.type not in (tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE)]
    return [(a.start[0], f"{a.string}.{c.string}") for a, b, c in zip(tokens, tokens[1:], tokens[2:])
            if a.string in ("np", "numpy") and b.string == "." and c.type == tokenize.NAME
            and c.string.startswith("_")]


def test_package_uses_public_numpy_only():
    """NumPy's private modules moved in 2.0 (numpy.core became numpy._core): code that
    reaches into them breaks on one side of that line."""
    found = {f"{p.relative_to(ROOT)}:{line}": text
             for folder in ("smplgpu", "kernels", "bench") for p in sorted((ROOT / folder).rglob("*.py"))
             for line, text in _private_numpy_uses(p)}
    assert not found


def test_private_numpy_check_sees_a_use(tmp_path):
    (tmp_path / "x.py").write_text('import numpy as np\nf = np._core.multiarray.scalar  # "np._x"\n'
                                   's = "np._core"\n')
    assert _private_numpy_uses(tmp_path / "x.py") == [(2, "np._core")]


def _declared_requirements():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        reqs += [r for r in extra if not r.startswith("smplgpu")]
    out = {}
    for req in reqs:
        name, spec = re.fullmatch(r"([A-Za-z0-9_.-]+)(?:\[[^\]]*\])?\s*([^;]*)", req).groups()
        out[name] = spec
    return out


def _version(text):
    """(major, minor, patch) of a release: '1.24' is 1.24.0, '2.13.0+cpu' is 2.13.0."""
    parts = [int(p) for p in re.findall(r"\d+", text.split("+")[0])[:3]]
    return tuple(parts + [0] * (3 - len(parts)))


def test_installed_versions_meet_the_declared_floors():
    """The running environment (CI's latest or its floors one) satisfies pyproject."""
    for name, spec in _declared_requirements().items():
        try:
            installed = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue  # an extra this environment did not install
        for op, version in re.findall(r"(>=|==|<)\s*([^,\s]+)", spec):
            ok = {">=": _version(installed) >= _version(version), "==": _version(installed) == _version(version),
                  "<": _version(installed) < _version(version)}[op]
            assert ok, f"{name} {installed} installed, pyproject declares {spec}"
