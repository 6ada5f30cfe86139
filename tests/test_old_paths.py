"""Every import path and `python -m` entry the README documents still works, and every
module path of the flat layout before the one-house move (smplgpu/old_paths.py) is the
module at its new home: the same object, so patches and isinstance hold."""
import importlib
import importlib.util
import os
import re
import subprocess
import sys

import pytest

import smplgpu
from smplgpu import old_paths

README = os.path.join(os.path.dirname(__file__), os.pardir, "README.md")
with open(README, encoding="utf-8") as _f:
    _TEXT = _f.read()
# dotted names in code spans: `smplgpu.x.y(...)`, `smplgpu.x.y` and `python -m smplgpu.x`
DOTTED = sorted(set(re.findall(r"`(?:python -m )?(smplgpu(?:\.[A-Za-z_]\w*)+)", _TEXT)))
MAIN_ENTRIES = sorted(set(re.findall(r"python -m (smplgpu(?:\.\w+)*)", _TEXT)))


def resolve(dotted: str):
    """The object `dotted` names: the longest importable module prefix, then attributes."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for name in parts[cut:]:
            obj = getattr(obj, name)
        return obj
    raise ModuleNotFoundError(dotted)


def test_the_readme_names_paths():
    assert len(DOTTED) > 10 and MAIN_ENTRIES


@pytest.mark.parametrize("dotted", DOTTED)
def test_a_documented_path_imports(dotted):
    assert resolve(dotted) is not None


@pytest.mark.parametrize("old", sorted(old_paths.MOVED))
def test_an_old_flat_path_is_the_module_at_its_new_home(old):
    new = importlib.import_module(f"smplgpu.{old_paths.MOVED[old]}")
    assert importlib.import_module(f"smplgpu.{old}") is new


@pytest.mark.parametrize("entry", MAIN_ENTRIES)
def test_a_documented_python_m_entry_runs(entry):
    """`python -m` finds it and it starts: `--help` exits 0 (in a fresh interpreter)."""
    done = subprocess.run([sys.executable, "-m", entry, "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("old", sorted(old_paths.MOVED))
def test_an_old_path_leaves_the_new_modules_own_spec(old):
    """Importing through an old name must not rebind the module's __spec__ to the alias:
    `python -m`, importlib.reload and find_spec of the new name read it."""
    new = f"smplgpu.{old_paths.MOVED[old]}"
    importlib.import_module(f"smplgpu.{old}")
    assert importlib.util.find_spec(new).name == new


def test_the_package_entry_runs():
    done = subprocess.run([sys.executable, "-m", "smplgpu", "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "usage" in done.stdout, done.stderr[-2000:]
    assert smplgpu.__version__


def test_python_m_on_an_old_path_resolves_relative_imports_at_the_new_home():
    # `python -m smplgpu.aot` runs backends/aot.py's code as __main__ under the old name;
    # build()'s function-local `from .warp_device import ...` must resolve in
    # smplgpu.backends, not in smplgpu (no architectures given: nothing is compiled). In a
    # fresh interpreter, as `python -m` starts one: here the old name is already imported.
    code = ("import runpy; ns = runpy.run_module('smplgpu.aot', run_name='not_main'); "
            "assert ns['__package__'] == 'smplgpu.backends', ns['__package__']; "
            "assert ns['build']([], None) == []")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr


PROVENANCE = os.path.join(os.path.dirname(__file__), os.pardir, "smplgpu", "data", "FREE_BODY_PROVENANCE.md")
with open(PROVENANCE, encoding="utf-8") as _f:
    _PROVENANCE = _f.read()
# every free-body command line the docs write, old module path or new: (module, arguments)
FREE_BODY_COMMANDS = re.findall(r"python -m (smplgpu(?:\.core)?\.free_body)([^`\n]*)", _TEXT + _PROVENANCE)


def test_the_documented_free_body_commands_run_as_written():
    """Each one's arguments are what its parser needs (the README once gave none: exit 2),
    and a wheel it names is the version the converter reads."""
    from smplgpu.core import free_body
    assert len(FREE_BODY_COMMANDS) >= 2
    for module, arguments in FREE_BODY_COMMANDS:
        args = free_body.build_parser().parse_args(arguments.split())  # SystemExit(2) if incomplete
        if args.wheel.endswith(".whl"):
            assert os.path.basename(args.wheel) == f"anny-{free_body.ANNY_VERSION}-py3-none-any.whl", module
    for text in (_TEXT, _PROVENANCE):
        assert f"pip download anny=={free_body.ANNY_VERSION} --no-deps" in text


@pytest.mark.parametrize("module", ["smplgpu.free_body", "smplgpu.core.free_body"])
def test_free_body_without_its_wheel_is_a_usage_error(tmp_path, module):
    """Exit 2 with one line naming the argument and how to get the wheel, not a traceback."""
    missing = str(tmp_path / "anny.whl")
    done = subprocess.run([sys.executable, "-m", module, missing, str(tmp_path / "out.npz")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr[-2000:]
    assert f"error: wheel: no file at {missing!r} (pip download anny==" in done.stderr
    assert "Traceback" not in done.stderr and not os.path.exists(tmp_path / "out.npz")


def test_the_readme_describes_what_read_cache_returns():
    """Every field of the VertexCache it returns, by name, in its paragraph; its docstring too."""
    from dataclasses import fields

    from smplgpu.formats.readers import read_cache
    from smplgpu.formats.stream import VertexCache
    paragraph = _TEXT[_TEXT.index("`smplgpu.formats.readers.read_cache("):].split("\n\n")[0]
    assert "`smplgpu.formats.stream.VertexCache`" in paragraph
    for field in fields(VertexCache):
        assert f"`{field.name}`" in paragraph, field.name
        assert f"`{field.name}`" in read_cache.__doc__, field.name
