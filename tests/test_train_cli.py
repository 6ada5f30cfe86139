"""`smplgpu train` keeps its inputs and the user's files (issue 30 items 3, 12, 14): no
output may be an input, every λ is finite and >= 0, reports are strict JSON, and
--pictures never replaces a file that this project did not write. Training itself is
stood in for where only the command's checks and writes are under test."""
import dataclasses
import json
import os

import numpy as np
import pytest
import training_data

import smplgpu
from smplgpu import cli, training
from smplgpu.training import trainer
from smplgpu.training.init import symmetry_map


@pytest.fixture(scope="module")
def truth():
    base = training_data.subset_model(smplgpu.load_model("default"), 300, seed=0)
    return training_data.ground_truth(base, seed=1)


@pytest.fixture
def inputs(truth, tmp_path):
    """Every kind of input train reads, as files under tmp_path/in: two subjects'
    registrations, a multi-shape set, held-out registrations, the model, a segmentation
    and a symmetry map."""
    folder = tmp_path / "in"
    folder.mkdir()
    verts, subjects, *_ = training_data.pose_set(truth, 2, 2, seed=9)
    paths = {"truth": folder / "truth.npz"}
    truth.save_npz(paths["truth"])
    for name, rows in (("s0", subjects == 0), ("s1", subjects == 1), ("shapes", slice(None)),
                       ("held", subjects == 0)):
        paths[name] = folder / f"{name}.npy"
        np.save(paths[name], verts[rows].astype(np.float32))
    paths["seg"] = folder / "seg.npy"
    np.save(paths["seg"], np.argmax(truth.weights, axis=1))
    paths["sym"] = folder / "sym.npy"
    np.save(paths["sym"], symmetry_map(truth.v_template)[0])
    return paths


def _argv(paths, *extra):
    return ["train", str(paths["s0"]), str(paths["s1"]), "--init", str(paths["truth"]), "-q",
            "--iterations", "1", "--betas", "1", "--fit-iterations", "1", *map(str, extra)]


def _stand_in(monkeypatch, model=None, report=None):
    """Training replaced by one that returns `model` (default: the init) and `report`;
    None for both: training must not be reached at all."""
    def fake(verts, subjects, init, **kwargs):
        if model is None and report is None:
            raise AssertionError("trained before the arguments were checked")
        return trainer.TrainResult(model=model or init, report=report or {"iterations": [{"rms_mm": 1.0}]},
                                   templates=None, joints=None, subjects=None)
    for module in (training, trainer):  # the package's name, which the command calls, and its home
        monkeypatch.setattr(module, "train", fake)


def _snapshot(folder):
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# --- item 3: an output over an input ------------------------------------------------

INPUT_OPTIONS = {"s0": None, "shapes": "--shapes", "held": "--held-out", "truth": None,
                 "seg": "--segmentation", "sym": "--symmetry"}


@pytest.mark.parametrize("output", ["-o", "--report", "--pictures"])
@pytest.mark.parametrize("kind", list(INPUT_OPTIONS))
def test_no_output_may_be_an_input(inputs, tmp_path, monkeypatch, capsys, kind, output):
    """`train tr/s1.pc2 tr/s2.pc2 -o tr/s1.pc2 --init default` exited 0 and replaced the
    registration by the model's zip; so would a report or a picture over any input."""
    _stand_in(monkeypatch)
    target = inputs[kind]
    extra = [INPUT_OPTIONS[kind], target] if INPUT_OPTIONS[kind] else []
    if output == "--pictures":  # the input under a picture's name: DIR/weights.png
        os.replace(target, target.parent / "weights.png")
        target = target.parent / "weights.png"
        if kind in ("s0", "truth"):
            inputs[kind] = target
        else:
            extra[1] = target
        extra += ["--pictures", target.parent, "-o", tmp_path / "m.npz"]
    elif output == "--report":
        extra += ["-o", tmp_path / "m.npz", "--report", target]
    else:
        extra += ["-o", target]
    before = _snapshot(tmp_path)
    assert cli.main(_argv(inputs, *extra)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.count(str(target)) == 2 and "is the input" in err, err
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("alias", ["symlink", "dotdot", "hardlink"])
def test_an_alias_of_an_input_is_that_input(inputs, tmp_path, monkeypatch, capsys, alias):
    _stand_in(monkeypatch)
    reg = inputs["s1"]
    if alias == "symlink":
        out = tmp_path / "model.npz"
        out.symlink_to(reg)
    elif alias == "dotdot":
        (tmp_path / "sub").mkdir()
        out = tmp_path / "sub" / ".." / "in" / "s1.npy"
    else:
        out = tmp_path / "model.npz"
        os.link(reg, out)
    before = _snapshot(tmp_path)
    assert cli.main(_argv(inputs, "-o", out)) == 2
    err = capsys.readouterr().err
    assert f"--output {out} is the input registrations {reg}" in err, err
    assert _snapshot(tmp_path) == before


def test_no_output_inside_an_input_folder(inputs, tmp_path, monkeypatch, capsys):
    """A folder of OBJ/PLY frames is one input, read whole: a model written into it
    changes the registration."""
    _stand_in(monkeypatch)
    frames = tmp_path / "frames.obj.d"
    frames.mkdir()
    assert cli.main(_argv(inputs, "--held-out", frames, "-o", frames / "model.npz")) == 2
    assert "lies inside the input folder --held-out" in capsys.readouterr().err
    assert not any(frames.iterdir())


def test_outputs_apart_from_each_other(inputs, tmp_path, monkeypatch, capsys):
    _stand_in(monkeypatch)
    pics = tmp_path / "pics"
    assert cli.main(_argv(inputs, "-o", pics / "weights.png", "--pictures", pics)) == 2
    assert "--pictures " + str(pics / "weights.png") + " is the model file --output" in capsys.readouterr().err
    assert not pics.exists()


# --- item 12: λs and strict JSON ----------------------------------------------------

@pytest.mark.parametrize("option,value", [("--lambda-p", "nan"), ("--lambda-y", "inf"),
                                          ("--lambda-w", "-1"), ("--lambda-j", "-inf"),
                                          ("--lambda-u", "-nan")])
def test_every_lambda_is_finite_and_not_negative(inputs, tmp_path, monkeypatch, capsys, option, value):
    """--lambda-p nan trained a model of zero correctives and wrote a report with bare NaN
    tokens (invalid JSON), exit 0."""
    _stand_in(monkeypatch)
    out = tmp_path / "out"
    assert cli.main(_argv(inputs, "-o", out / "m.npz", "--pictures", out / "pics", f"{option}={value}")) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{option} must be finite and >= 0" in err, err
    assert not out.exists()


def test_lambdas_refuse_non_finite_or_negative_values():
    for key, value in (("P", float("nan")), ("Y", float("inf")), ("W", -0.5)):
        with pytest.raises(ValueError, match=f"lambdas.{key} must be finite and >= 0"):
            training.Lambdas(**{key: value})
    with pytest.raises(TypeError, match="lambdas.J must be a number"):
        training.Lambdas(J="1")
    assert training.Lambdas(P=0.0, W=0.0).P == 0.0


def test_a_zero_lambda_trains(truth):
    """λ = 0 switches a term off: its energy is still reported (unweighted), not a
    division by zero."""
    verts, subjects, *_ = training_data.pose_set(truth, 2, 3, seed=9)
    result = training.train(verts, subjects, truth, iterations=1, n_betas=1, fit_iterations=1,
                            lambdas=training.Lambdas(Y=0.0, J=0.0, P=0.0, W=0.0))
    row = result.report["iterations"][-1]
    assert all(np.isfinite(row[k]) for k in ("E_D", "E_Y", "E_J", "E_P", "E_W", "E")), row
    assert row["E"] == row["E_D"]


def test_reports_are_strict_json(inputs, tmp_path, monkeypatch, capsys):
    """A report holding NaN is refused whole, before the model is written either."""
    _stand_in(monkeypatch, report={"iterations": [{"rms_mm": float("nan")}]})
    out = tmp_path / "out"
    assert cli.main(_argv(inputs, "-o", out / "m.npz")) == 2
    assert "not written" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(ValueError, match="NaN or infinite"):
        training.write_report({"E": float("inf")}, tmp_path / "r.json")
    assert not (tmp_path / "r.json").exists()


# --- item 14: --pictures keeps the user's files -------------------------------------

def test_pictures_never_replace_a_users_file(truth, inputs, tmp_path, monkeypatch, capsys):
    pytest.importorskip("matplotlib")
    pics = tmp_path / "pics"
    pics.mkdir()
    mine = pics / "weights.png"
    mine.write_bytes(b"my own picture")
    _stand_in(monkeypatch)  # refused before any work
    assert cli.main(_argv(inputs, "-o", tmp_path / "m.npz", "--pictures", pics)) == 2
    assert f"{mine} is not a picture that this project wrote" in capsys.readouterr().err
    assert mine.read_bytes() == b"my own picture" and not (tmp_path / "m.npz").exists()

    # this project's pictures are replaced on a rerun: the same bytes, or other bytes
    # (another model) that its record names
    mine.unlink()
    _stand_in(monkeypatch, model=truth)
    assert cli.main(_argv(inputs, "-o", tmp_path / "m.npz", "--pictures", pics)) == 0
    first = _snapshot(pics)
    assert cli.main(_argv(inputs, "-o", tmp_path / "m.npz", "--pictures", pics)) == 0
    assert _snapshot(pics) == first
    other = dataclasses.replace(truth, posedirs=truth.posedirs * 3, weights=truth.weights[:, ::-1].copy())
    _stand_in(monkeypatch, model=other)
    assert cli.main(_argv(inputs, "-o", tmp_path / "m.npz", "--pictures", pics)) == 0
    second = _snapshot(pics)
    assert all(second[p] != first[p] for p in (pics / "weights.png", pics / "correctives.png"))
    json.loads((pics / ".smplgpu-pictures.json").read_text())

    # a user's file there later, a link, a folder: refused, nothing replaced
    for name, make, message in (
            ("correctives.png", lambda p: p.write_bytes(b"edited by hand"), "is not a picture that this project wrote"),
            ("weights.png", lambda p: p.symlink_to(inputs["seg"]), "is not a picture that this project wrote"),
            ("weights.png", lambda p: p.mkdir(), "is a folder")):
        picture = pics / name
        picture.unlink()
        make(picture)
        before = _snapshot(tmp_path)
        assert cli.main(_argv(inputs, "-o", tmp_path / "m.npz", "--pictures", pics)) == 2
        assert f"{picture} {message}" in capsys.readouterr().err
        assert _snapshot(tmp_path) == before and (picture.is_symlink() or not picture.is_file()
                                                  or picture.read_bytes() == b"edited by hand")
        if picture.is_dir() and not picture.is_symlink():
            picture.rmdir()
        else:
            picture.unlink()
        picture.write_bytes(second[picture])


# --- issue 26 item 6: the progress of a run whose stderr is a log file or a pipe -----

def test_progress_off_a_terminal_is_one_line_per_alternation(inputs, tmp_path, capsys):
    """Into a log (stderr not a terminal, as under capsys), tqdm's bar wrote its
    carriage-return redraws and nothing a reader could follow: now one plain line per
    alternation, with its energy and held-out error."""
    out = tmp_path / "m.npz"
    argv = [a for a in _argv(inputs, "-o", out, "--held-out", inputs["held"]) if a != "-q"]
    argv[argv.index("--iterations") + 1] = "2"
    assert cli.main(argv) in (0, 1)  # 1: no step improved on --init (a 2 × 2 set)
    err = capsys.readouterr().err
    rows = json.loads(out.with_suffix(".report.json").read_text())["iterations"]
    lines = [line for line in err.splitlines() if line.startswith("train: iteration ")]
    assert "\r" not in err
    assert len(lines) == len(rows) >= 1, err
    for line, row in zip(lines, rows):
        assert line.startswith(f"train: iteration {row['iteration']}/2: E ") and "held out" in line, line


# --- the pickle beside the model (issue 26 item 5) -----------------------------------

def test_the_pickle_never_replaces_a_users_file(inputs, tmp_path, monkeypatch, capsys):
    """SMPL_NEUTRAL.pkl beside -o that this project did not write (the official model in
    a models folder) is refused before any work; one that train wrote is replaced."""
    out = tmp_path / "models" / "smpl"
    out.mkdir(parents=True)
    official = out / "SMPL_NEUTRAL.pkl"
    official.write_bytes(b"the official SMPL model")
    _stand_in(monkeypatch)  # training must not be reached
    assert cli.main(_argv(inputs, "-o", out / "mine.npz")) == 2
    assert "SMPL_NEUTRAL.pkl is there and this project did not write it" in capsys.readouterr().err
    assert official.read_bytes() == b"the official SMPL model" and not (out / "mine.npz").exists()
    official.unlink()
    _stand_in(monkeypatch, model=smplgpu.load_model(inputs["truth"]))
    for _ in range(2):  # the second run replaces the pickle the first wrote
        assert cli.main(_argv(inputs, "-o", out / "mine.npz")) == 0
        assert smplgpu.load_model(official).n_verts == smplgpu.load_model(inputs["truth"]).n_verts


@pytest.mark.parametrize("joints, name", [(24, "SMPL_FEMALE.pkl"), (52, "SMPLH_FEMALE.pkl"),
                                          (55, "SMPLX_FEMALE.pkl"), (16, None)])
def test_the_pickle_is_named_by_the_models_type(tmp_path, joints, name):
    """smplx.create takes the model type from the name's prefix: a trained SMPL-H or
    SMPL-X model is not written as SMPL_*.pkl; a topology without a published layout
    (MANO's 16 joints here, or a custom one) gets the .npz alone."""
    from smplgpu.training.files import model_paths
    npz, pkl = model_paths(str(tmp_path / "m.npz"), "female", joints)
    assert npz == str(tmp_path / "m.npz")
    assert pkl == (None if name is None else str(tmp_path / name))


def test_a_pickle_name_and_gender_that_disagree_are_refused(inputs, tmp_path, monkeypatch, capsys):
    _stand_in(monkeypatch)
    assert cli.main(_argv(inputs, "-o", tmp_path / "SMPL_MALE.pkl", "--gender", "female")) == 2
    assert "names a male model, --gender says female" in capsys.readouterr().err


def test_device_cpu_without_backend_trains(inputs, tmp_path, monkeypatch):
    """--device cpu alone runs on the numpy backend (the float64 reference), as fit does."""
    seen = {}

    def fake(verts, subjects, init, **kwargs):
        seen.update(kwargs)
        return trainer.TrainResult(model=init, report={"iterations": [{"rms_mm": 1.0}]},
                                   templates=None, joints=None, subjects=None)
    for module in (training, trainer):
        monkeypatch.setattr(module, "train", fake)
    assert cli.main(_argv(inputs, "-o", tmp_path / "m.npz", "--device", "cpu")) == 0
    assert (seen["backend"], seen["device"]) == ("numpy", None)


@pytest.mark.parametrize("extra, named", [(("--fit-vertices", "99999"), "--fit-vertices must be in 1.."),
                                          (("--betas", "0"), "--betas must be an integer >= 1")])
def test_argument_errors_name_the_option(inputs, tmp_path, capsys, extra, named):
    argv = _argv(inputs, "-o", tmp_path / "m.npz")
    argv = argv[:argv.index("--betas")] + argv[argv.index("--betas") + 2:] + list(extra)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert named in err and "fit_vertices" not in err and "n_betas" not in err and "None" not in err
