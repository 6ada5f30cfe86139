"""Nothing outside -o, inputs never overwritten, and a file no job of this project
wrote is never replaced: links, globs, name collisions, reserved names, users' own
manifests (README, "What a job guarantees").
A small model keeps these fast."""
import json
import os

import job_cases
import numpy as np
import pytest
from job_cases import cache, cli, corpus, motion
from outputs import tree

import smplgpu
from smplgpu.jobs.errors import JobError
from smplgpu.jobs.synth import SynthSettings, run_synth

model_path = job_cases.model_path  # the small model every test here takes: a fixture


def test_output_folder_linked_to_the_inputs_is_refused(tmp_path, model_path):
    np.save(tmp_path / "p.npy", np.zeros((3, 156), np.float32))
    before = (tmp_path / "p.npy").read_bytes()
    os.symlink(tmp_path, tmp_path.parent / (tmp_path.name + "-link"))
    r = cli("cache", tmp_path / "p.npy", "-o", str(tmp_path) + "-link", "--format", "npy",
            "--model", model_path, "--backend", "numpy", "-q")
    assert r.returncode == 2 and "lies in the input tree" in r.stderr
    assert (tmp_path / "p.npy").read_bytes() == before


def test_glob_with_dotdot_writes_nothing_outside(tmp_path, model_path):
    motion(tmp_path / "in" / "w.npz")
    (tmp_path / "x" / "a").mkdir(parents=True)
    os.chdir(tmp_path)
    r = cli("cache", "x/[a]/../../in/*.npz", "-o", "x", "--model", model_path, "--backend", "numpy", "-q")
    assert r.returncode == 2 and "'..' after a wildcard" in r.stderr
    assert sorted(os.listdir(tmp_path / "in")) == ["w.npz"]


def test_output_inside_the_input_tree_is_refused_when_inputs_lie_under_it(tmp_path, model_path):
    corpus(tmp_path / "in", n=2)
    motion(tmp_path / "in" / "out" / "stray.npz")
    with pytest.raises(JobError, match="lies in the input tree"):
        cache([tmp_path / "in"], tmp_path / "in" / "out", model_path)
    os.unlink(tmp_path / "in" / "out" / "stray.npz")  # outputs of its own are not inputs
    assert cache([tmp_path / "in"], tmp_path / "in" / "out", model_path, format="npy").ok
    assert cache([tmp_path / "in"], tmp_path / "in" / "out", model_path, format="npy").skipped == 2


def test_a_link_inside_the_output_folder_cannot_take_an_output_outside(tmp_path, model_path):
    corpus(tmp_path / "in", n=2)
    (tmp_path / "out").mkdir()
    (tmp_path / "elsewhere").mkdir()
    os.symlink(tmp_path / "elsewhere", tmp_path / "out" / "s0")
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path)
    assert [os.path.basename(p) for p, _ in summary.failures] == ["m0.npz"]
    assert "outside the output folder" in summary.failures[0][1]
    assert os.listdir(tmp_path / "elsewhere") == [] and summary.sequences == 1


def test_names_with_spaces_non_ascii_and_non_utf8_bytes_are_cached_and_resumed(tmp_path, model_path):
    names = ["sp ace/ünï/wälk 01.npz", os.fsdecode(b"bad\xff.npz")]  # Linux names are bytes
    for i, name in enumerate(names):
        motion(os.path.join(tmp_path, "in", name), seed=i)
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path)
    assert summary.ok and summary.sequences == 2, summary.report()
    assert os.path.isfile(os.path.join(tmp_path, "out", os.fsdecode(b"bad\xff.pc2")))
    assert cache([tmp_path / "in"], tmp_path / "out", model_path).skipped == 2


def test_per_frame_folders_cannot_collide_with_a_sequence_folder(tmp_path, model_path):
    motion(tmp_path / "in" / "a.npz", frames=2)
    motion(tmp_path / "in" / "a" / "b.npz", frames=3)
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path, format="obj")
    assert summary.ok and summary.sequences == 2
    assert len(os.listdir(tmp_path / "out" / "a.obj.d")) == 2
    assert len(os.listdir(tmp_path / "out" / "a" / "b.obj.d")) == 3
    assert cache([tmp_path / "in"], tmp_path / "out", model_path, format="obj").skipped == 2


def test_reserved_names_and_files_smplgpu_did_not_write_are_never_replaced(tmp_path, model_path):
    motion(tmp_path / "in" / "faces-small.npz")
    motion(tmp_path / "in" / "mine.npz")
    motion(tmp_path / "in" / "ok.npz")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "mine.npy").write_bytes(b"a user's file")
    summary = cache([tmp_path / "in"], tmp_path / "out", model_path, format="npy")
    reasons = {os.path.basename(p): r for p, r in summary.failures}
    assert "reserves" in reasons["faces-small.npz"] and "not written by smplgpu" in reasons["mine.npz"]
    assert (tmp_path / "out" / "mine.npy").read_bytes() == b"a user's file"
    np.testing.assert_array_equal(np.load(tmp_path / "out" / "faces-small.npy"),
                                  smplgpu.load_model(model_path).faces)
    assert summary.sequences == 1


@pytest.mark.parametrize("form", ["folder", "glob"])
def test_link_loops_visit_each_real_folder_once(tmp_path, model_path, form):
    inputs = corpus(tmp_path / "in", n=3)
    os.symlink("..", tmp_path / "in" / "s0" / "loop")
    spec = tmp_path / "in" if form == "folder" else str(tmp_path / "in") + "/**/*.npz"
    summary = cache([spec], tmp_path / "out", model_path)
    assert summary.ok and summary.sequences == len(inputs)
    assert len([f for f in tree(tmp_path / "out") if f.endswith(".pc2")]) == len(inputs)


def test_a_refused_job_leaves_nothing_in_the_input_tree(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    with pytest.raises(JobError):
        cache([tmp_path / "in"], tmp_path / "in", model_path)
    assert sorted(os.listdir(tmp_path / "in")) == ["s0"]


def test_a_damaged_manifest_never_makes_a_users_file_ours(tmp_path, model_path):
    corpus(tmp_path / "in", n=2)
    out = tmp_path / "out"
    cache([tmp_path / "in"], out, model_path)
    with open(out / "manifest.jsonl", "ab") as f:
        f.write(b"garbage\n")
    motion(tmp_path / "in" / "d.npz")
    (out / "d.pc2").write_bytes(b"the user's own cache")
    summary = cache([tmp_path / "in"], out, model_path)
    assert (out / "d.pc2").read_bytes() == b"the user's own cache"
    assert [os.path.basename(p) for p, _ in summary.failures] == ["d.npz"]


@pytest.mark.parametrize("job", ["cache", "synth"])
@pytest.mark.parametrize("mine", [b'{"name": "my dataset", "rows": 3}\nnotes of mine\n',
                                  # json.dump writes no newline: the line is read neither as a
                                  # record nor as damage
                                  json.dumps({"name": "my dataset", "rows": 3}).encode()])
def test_a_users_own_manifest_jsonl_is_never_appended_to(tmp_path, model_path, job, mine):
    corpus(tmp_path / "in", n=1)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "manifest.jsonl").write_bytes(mine)
    with pytest.raises(ValueError, match="holds no smplgpu record"):
        if job == "cache":
            cache([tmp_path / "in"], tmp_path / "out", model_path)
        else:
            run_synth(SynthSettings(outdir=str(tmp_path / "out"), count=2, shard_size=2, backend="numpy",
                                    progress=False))
    assert (tmp_path / "out" / "manifest.jsonl").read_bytes() == mine
    assert sorted(os.listdir(tmp_path / "out")) in (["manifest.jsonl"], [".smplgpu-locks", "manifest.jsonl"])


def test_a_blank_manifest_jsonl_is_taken(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    (tmp_path / "blank").mkdir()
    (tmp_path / "blank" / "manifest.jsonl").write_bytes(b"\n  \n")  # nothing in it: taken
    cache([tmp_path / "in"], tmp_path / "blank", model_path)


def test_a_manifest_that_is_a_link_is_refused(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    (tmp_path / "out").mkdir()
    os.symlink(victim, tmp_path / "out" / "manifest.jsonl")
    with pytest.raises(ValueError, match="is a link"):
        cache([tmp_path / "in"], tmp_path / "out", model_path)
    assert victim.read_text() == "keep"


def test_synth_never_replaces_a_shard_it_did_not_write(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "shard_00000.npz").write_bytes(b"mine")
    summary = run_synth(SynthSettings(outdir=str(out), count=20, shard_size=10, backend="numpy", progress=False))
    assert (out / "shard_00000.npz").read_bytes() == b"mine"
    assert [name for name, _ in summary.failures] == ["shard_00000.npz"] and summary.written == 1
