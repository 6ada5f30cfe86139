"""The files of a `smplgpu train` run: registration caches and index arrays read with
their checks, every output checked against every input before any work, the model in
both layouts (smplx's .npz and the published SMPL .pkl that smplx's `SMPL` class
reads), and the pictures written without ever replacing a file that this project did
not write."""
from __future__ import annotations

import hashlib
import io
import json
import os
import re

import numpy as np

from ..core.atomic import atomic_write, file_hash
from ..core.families import type_of
from ..core.limits import check_extent, npy_file_shape
from ..core.model import COMPONENTS_KEY
from ..core.random_model import write_published_pkl
from ..formats.readers import read_cache
from .pictures import save_corrective_picture, save_weights_picture

PICTURES = ("weights.png", "correctives.png")
GENDERS = ("neutral", "female", "male")
# The published .pkl name's model type, as smplx.create reads it, by family
PICKLE_PREFIXES = {"smpl": "SMPL", "smplh": "SMPLH", "smplx": "SMPLX"}
# Beside the pictures: the SHA-256 of each picture train wrote there, so that a rerun
# replaces its own pictures and never a user's file of the same name.
PICTURES_RECORD = ".smplgpu-pictures.json"


def read_registrations(paths, n_verts):
    """Each cache's vertices, NaN, Inf and coordinates beyond MAX_COORDINATE refused by file."""
    caches = []
    for path in paths:
        caches.append(read_cache(path, n_verts).vertices)
        check_extent(f"{path}: vertices", caches[-1])
    return caches


def read_subjects(paths, n_verts):
    """One cache a subject: (R×N×3 vertices of them all, R subject indices 0..S−1)."""
    caches = read_registrations(paths, n_verts)
    return np.concatenate(caches), np.repeat(np.arange(len(caches)), [len(v) for v in caches])


def model_paths(output, gender="neutral", n_joints=24):
    """(the .npz, the .pkl or None) a train run writes for `-o output` and a model of
    `n_joints` joints: `output` and <TYPE>_<GENDER>.pkl beside it (SMPL_, SMPLH_ or
    SMPLX_: the name `smplx.create` looks for in a folder and takes the model type
    from; None for other topologies, which have no published layout), or, where
    `output` names a .pkl, that and the .npz beside it. A .pkl named with a gender
    other than `gender` is a ValueError."""
    if gender not in GENDERS:
        raise ValueError(f"--gender must be one of {', '.join(GENDERS)}, got {gender!r}")
    stem, ext = os.path.splitext(output)
    if ext.lower() == ".pkl":
        named = re.fullmatch(r"(?:SMPL|SMPLH|SMPLX)_(NEUTRAL|FEMALE|MALE)", os.path.basename(stem), re.IGNORECASE)
        if named and named.group(1).lower() != gender:
            raise ValueError(f"--output {output} names a {named.group(1).lower()} model, --gender says {gender}")
        return stem + ".npz", output
    prefix = PICKLE_PREFIXES.get(type_of(n_joints))
    if prefix is None:
        return output, None
    return output, os.path.join(os.path.dirname(output), f"{prefix}_{gender.upper()}.pkl")


def check_pickle_replaceable(path) -> None:
    """The pickle train would write beside the .npz (a name it chose, not one the user
    gave) may replace only a pickle that this project wrote (its `COMPONENTS_KEY`
    marks it): the official SMPL_NEUTRAL.pkl in a models folder is never replaced."""
    if path is None or not os.path.lexists(path):
        return
    ours = os.path.isfile(path) and not os.path.islink(path)
    if ours:
        with open(path, "rb") as f:
            ours = COMPONENTS_KEY.encode() in f.read()
    if not ours:
        raise ValueError(f"--output: {path} is there and this project did not write it; not replaced "
                         "(name the pickle with -o NAME.pkl, or choose another folder)")


def write_model_pickle(model, path) -> None:
    """`model` in the published SMPL .pkl layout (atomic), every array plain NumPy: what
    smplx's `SMPL(model_path=...)` and `smplx.create` read with NumPy alone. The
    published files' chumpy objects need chumpy, which no longer installs on current
    NumPy (smplx's tools/clean_ch.py strips them the same way), and their scipy csc
    regressors need scipy, under a module path (`scipy.sparse.csc`) that SciPy 2 removes."""
    f64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
    write_published_pkl(model, path, version="1.1.0", extra={
        "shapedirs": f64(model.shapedirs), "J_regressor": f64(model.J_regressor),
        "J_regressor_prior": f64(model.J_regressor)})


def load_indices(option, path):
    """--segmentation / --symmetry: a .npy of indices, its header checked against the
    file's size first (np.load allocates what a header declares, from a 4 kB file too)."""
    if path is None:
        return None
    try:
        npy_file_shape(path)
        return np.load(path, allow_pickle=False)
    except ValueError as e:
        raise ValueError(f"{option} {path}: not a .npy of vertex indices ({e})") from None


def _same_file(a, b):
    """Whether paths a and b name one file: equal once links and '..' are resolved, or
    one inode (hard links)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them is not there yet
        return False


def _inside(path, folder):
    folder = os.path.realpath(folder)
    return os.path.isdir(folder) and os.path.commonpath([os.path.realpath(path), folder]) == folder


def check_paths(outputs, inputs) -> None:
    """Before any work, ValueError in one line naming both paths unless every output is
    a file path apart from every other output and from every input (and outside every
    input folder, which is read whole). outputs: (option, path, what it holds) triples;
    inputs: (option, path) pairs, those not there left out (a model name as --init)."""
    for option, path, _ in outputs:
        if os.path.isdir(path):
            raise ValueError(f"{option} {path} is a folder; give a file path")
    for i, (option, path, _) in enumerate(outputs):
        for first_option, first, what in outputs[:i]:
            if _same_file(first, path):
                raise ValueError(f"{option} {path} is {what} {first_option} {first}; one would replace the other")
    for out_option, out, _ in outputs:
        for in_option, source in inputs:
            if not os.path.lexists(source):
                continue
            if _same_file(out, source):
                raise ValueError(f"{out_option} {out} is the input {in_option} {source}; "
                                 "training would replace its own input")
            if _inside(out, source):
                raise ValueError(f"{out_option} {out} lies inside the input folder {in_option} {source}; "
                                 "training would change its own input")


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _recorded(folder) -> dict:
    """{picture name: [SHA-256 of the bytes train wrote there]} from the folder's record."""
    path = os.path.join(folder, PICTURES_RECORD)
    if not os.path.lexists(path):
        return {}
    try:
        if os.path.islink(path) or not os.path.isfile(path):
            raise ValueError("not a regular file")
        with open(path, encoding="utf-8") as f:
            record = json.load(f)
        if not (isinstance(record, dict) and all(isinstance(v, list) for v in record.values())):
            raise ValueError("not a record")
    except (ValueError, OSError):  # JSON and Unicode decoding errors are ValueErrors
        raise ValueError(f"--pictures {folder}: {path} is not the record of pictures that this "
                         "project writes; nothing replaced") from None
    return record


def check_pictures(folder, images=None) -> dict:
    """The folder's record, after a ValueError naming the first file at a picture's path
    that this project did not write: neither recorded as written by train nor (with
    `images`, {name: the bytes about to be written}) those very bytes. Nothing is
    replaced then; a link or a folder there is never ours."""
    if os.path.lexists(folder) and not os.path.isdir(folder):
        raise ValueError(f"--pictures {folder} is not a folder")
    record = _recorded(folder)
    for name in PICTURES:
        path = os.path.join(folder, name)
        if not os.path.lexists(path):
            continue
        ours = set(record.get(name, ())) | ({_digest(images[name])} if images else set())
        if os.path.islink(path) or not os.path.isfile(path) or file_hash(path) not in ours:
            raise ValueError(f"--pictures {folder}: {path} is not a picture that this project wrote; "
                             "not replaced (move it, or choose another folder)")
    return record


def _png(save, models, titles) -> bytes:
    buffer = io.BytesIO()
    save(models, titles, buffer)
    return buffer.getvalue()


def _write_record(folder, record) -> None:
    text = json.dumps(record, indent=1, sort_keys=True).encode()
    atomic_write(os.path.join(folder, PICTURES_RECORD), lambda f: f.write(text))


def write_pictures(folder, start, learned) -> None:
    """folder/weights.png (dominant joint of `start` and `learned`) and
    folder/correctives.png (‖𝒫_i‖ of `learned`), each replacing only a picture that
    this project wrote (`check_pictures`), atomically."""
    images = {"weights.png": _png(save_weights_picture, [start, learned], ["start", "learned"]),
              "correctives.png": _png(save_corrective_picture, [learned], ["learned"])}
    old = check_pictures(folder, images)
    new = {name: [_digest(data)] for name, data in images.items()}
    # the record names the old and the new bytes while pictures are replaced, so that a
    # picture stays ours whichever step an interruption stops at
    _write_record(folder, {name: sorted(set(old.get(name, ())) | set(new[name])) for name in PICTURES})
    for name, data in images.items():
        atomic_write(os.path.join(folder, name), lambda f, data=data: f.write(data))
    _write_record(folder, new)
