"""Choosing a body model per motion sequence: one model file for all, or a folder of
model files picked by each sequence's gender and model type."""
from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass

from ..core.families import FAMILIES, type_of
from ..core.loaders import load_model
from ..core.model_stack import topology_groups
from .files import name_key

MODEL_EXTENSIONS = (".pkl", ".npz")


def gender_from_name(path: str) -> str:
    """The gender a model file's name says (SMPL_MALE.pkl, basicModel_f_..., female/), else neutral."""
    tokens = re.split(r"[^a-z]+", path.lower())
    for gender, aliases in (("female", {"female", "f"}), ("male", {"male", "m"}),
                            ("neutral", {"neutral", "n"})):
        if aliases & set(tokens):
            return gender
    return "neutral"


@dataclass(frozen=True)
class Choice:
    """The model a sequence gets: `key` names it in outputs; `note` says why it is not
    the sequence's own type and gender (empty when it is); `gender`, the model's own
    (from its file's name), which an output made with it records."""

    key: str
    model: object
    note: str = ""
    gender: str = "neutral"


class ModelLibrary:
    """`spec`: a model file, "default", "synthetic", or a folder of model files (each
    file's gender is read from its name: SMPL_MALE.pkl, basicModel_f_..., smplh/female/
    model.npz). Models load on first use."""

    def __init__(self, spec):
        self.spec = os.fspath(spec)
        self._models = {}
        self._groups = None
        if os.path.isdir(self.spec):
            self.files = sorted(os.path.join(d, f) for d, _, fs in os.walk(self.spec) for f in fs
                                if f.lower().endswith(MODEL_EXTENSIONS))
            if not self.files:
                raise ValueError(f"--model folder {self.spec!r} holds no .pkl/.npz model files")
            self._check_keys()
            self._entries = None
            self._folder_entries()  # every model is checked before a job touches anything
        else:
            self.files = None
            if self.spec not in ("default", "synthetic") and not os.path.isfile(self.spec):
                raise ValueError(f"--model {self.spec!r}: no model file or folder there "
                                 "(or 'default', the built-in free body)")
            self._load(self.spec)

    def fingerprint(self) -> str:
        """Changes when any model file that may be used changes (for resume)."""
        # by where the files are, not how the path is spelled (a rerun from another folder,
        # or 'models/' for 'models', resumes); a file keeps its name as given: it is its key
        if self.files is not None:
            where, named = os.path.realpath(self.spec), [(os.path.relpath(p, self.spec), p) for p in self.files]
        elif os.path.isfile(self.spec):
            where, named = os.path.realpath(os.path.dirname(os.path.abspath(self.spec))), [
                (os.path.basename(self.spec), self.spec)]
        else:
            where, named = self.spec, []
        h = hashlib.sha256(os.fsencode(where))
        for name, path in named:
            st = os.stat(path)
            h.update(os.fsencode(f"{name}:{st.st_size}:{st.st_mtime_ns}"))
        return h.hexdigest()[:16]

    def _load(self, key):
        if key not in self._models:
            self._models[key] = load_model(key)
        return self._models[key]

    def _folder_entries(self):
        if self._entries is None:  # (path, gender, type), read once
            self._entries = []
            for path in self.files:
                model = self._load(path)
                self._entries.append((path, gender_from_name(os.path.relpath(path, self.spec)),
                                      type_of(model.n_joints)))
        return self._entries

    def _check_keys(self) -> None:
        """Two files of one key (smpl/female.npz and smpl_female.npz, female.npz beside
        female.pkl) would pose, name and ship the topology of different models under one
        name; keys that differ only in case collide too (topology-<key>.obj on macOS and
        Windows)."""
        seen = {}
        for path in self.files:
            key = name_key(self._key(path))
            if key in seen:
                first, second = (os.path.relpath(p, self.spec) for p in (seen[key], path))
                raise ValueError(f"--model folder {self.spec!r}: {first} and {second} would both be model "
                                 f"{self._key(path)!r} in outputs; rename or remove one")
            seen[key] = path

    def _key(self, path) -> str:
        """The name a model file's outputs record."""
        if self.files is None:
            return os.path.splitext(os.path.basename(self.spec))[0] or self.spec
        return os.path.splitext(os.path.relpath(path, self.spec))[0].replace(os.sep, "_")

    def same_topology(self, key: str) -> dict:
        """The library's models sharing model `key`'s topology (itself among them), by
        key in a fixed order: the models one engine can pose in one launch."""
        if self._groups is None:
            paths = self.files or [self.spec]
            named = {self._key(p): self._load(p) for p in paths}
            self._groups = {k: {g: named[g] for g in group}
                            for group in topology_groups(named) for k in group}
        return self._groups[key]

    def choose(self, gender: str, model_type: str) -> Choice:
        """The model for a `gender` `model_type` sequence, in this order: same type and
        gender; same type, neutral; another type, same gender; another type, neutral;
        then any model of the type, then any model (joints are mapped by name)."""
        if self.files is None:
            return Choice(self._key(self.spec), self._load(self.spec),
                          gender=gender_from_name(os.path.basename(self.spec)))
        entries = [e for e in self._folder_entries() if self._can_pose(e[0], model_type)]
        for same_type, want_gender in ((True, gender), (True, "neutral"), (False, gender),
                                       (False, "neutral"), (True, None), (False, None)):
            for path, g, t in entries:
                if (t == model_type) == same_type and want_gender in (None, g):
                    key = self._key(path)
                    notes = []
                    if t != model_type:
                        notes.append(f"a {t} model for a {model_type} sequence: its betas belong to "
                                     "another shape space")
                    if g != gender:
                        notes.append(f"{g} model for a {gender} sequence")
                    return Choice(key, self._load(path), "; ".join(notes), gender=g)
        raise ValueError(f"no model in {self.spec!r} can pose a {gender} {model_type} sequence "
                         "(none shares most of its joints)")

    def genders(self) -> list:
        """The genders of the folder's models, sorted (a model file: its name's alone)."""
        if self.files is None:
            return [gender_from_name(os.path.basename(self.spec))]
        return sorted({g for _, g, _ in self._folder_entries()})

    def _can_pose(self, path, model_type) -> bool:
        """A model of another type poses a sequence only if it has most of the
        sequence's joints by name (a MANO hand never poses a body)."""
        family = FAMILIES.get(model_type)
        if family is None:
            return True
        names = set(self._load(path).joint_names)
        return len(names & set(family.joint_names)) * 2 >= min(len(names), family.n_joints)


__all__ = ["Choice", "ModelLibrary"]
