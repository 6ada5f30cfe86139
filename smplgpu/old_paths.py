"""Module paths of the flat layout before the one-house move, still importable: each old
name is the module at its new home (the same object, so patches and isinstance hold),
`python -m` included. Nothing in the package imports through them."""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys

MOVED = {  # old module under smplgpu -> its home now
    "aot": "backends.aot",
    "cache_job": "jobs.cache",
    "cache_readers": "formats.readers",
    "counter_rng": "synth.counter_rng",
    "dataset": "jobs.dataset",
    "demo": "jobs.demo",
    "distributed": "jobs.distributed",
    "families": "core.families",
    "fingerprint": "jobs.fingerprint",
    "fit_device": "fitting.device_loop",
    "fit_job": "jobs.fit",
    "fit_passes": "fitting.passes",
    "fit_solve": "fitting.solve",
    "free_body": "core.free_body",
    "inputs": "core.inputs",
    "jobfiles": "jobs.files",
    "library": "jobs.library",
    "limits": "core.limits",
    "loaders": "core.loaders",
    "manifest": "jobs.manifest",
    "mesh_blocks": "backends.mesh_blocks",
    "model": "core.model",
    "model_stack": "core.model_stack",
    "motion": "formats.motion",
    "outputs": "core.outputs",
    "procedural": "synth.procedural",
    "rotations": "core.rotations",
    "scheduler": "jobs.scheduler",
    "synth_device": "synth.device",
    "synth_sampling": "synth.sampling",
    "synthetic": "core.random_model",
    "training_pictures": "training.pictures",
    "training_warp": "training.data_warp",
    "writers": "formats.writers",
}


class _AliasSpec(importlib.machinery.ModuleSpec):
    """An old name's spec whose package is the new home's: `python -m` sets __package__
    from it, so the module's relative imports resolve where the module now lives."""

    def __init__(self, name, loader, origin, home):
        super().__init__(name, loader, origin=origin)
        self.home = home

    @property
    def parent(self):
        return self.home


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path=None, target=None):
        package, _, leaf = fullname.rpartition(".")
        if package != __package__ or leaf not in MOVED:
            return None
        # the new file as origin: `python -m` puts it in sys.argv[0]
        target = importlib.util.find_spec(self._target(fullname))
        return _AliasSpec(fullname, self, origin=target.origin, home=target.parent)

    def _target(self, fullname):
        return f"{__package__}.{MOVED[fullname.rpartition('.')[2]]}"

    def create_module(self, spec):
        module = importlib.import_module(self._target(spec.name))
        spec.loader_state = module.__spec__  # the import machinery sets __spec__ to the alias's
        return module

    def exec_module(self, module):  # already executed at its new home: give its own spec back
        module.__spec__ = module.__spec__.loader_state

    def get_code(self, fullname):  # python -m smplgpu.<old>: run the new module as __main__
        return importlib.util.find_spec(self._target(fullname)).loader.get_code(self._target(fullname))


def install() -> None:
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
