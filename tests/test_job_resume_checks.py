"""Resume checks what is there: the fingerprint (settings, models, compute identity),
the input, the output's size, frames and hash; damaged manifests and older layouts
(README, "What a job guarantees").
A small model keeps these fast."""
import json
import os

import job_cases
import pytest
from conftest import BACKENDS
from job_cases import cache, corpus
from outputs import tree

from smplgpu.jobs.synth import SynthSettings, run_synth

model_path = job_cases.model_path  # the small model every test here takes: a fixture


def test_resume_redoes_altered_outputs_and_keeps_files_changed_since(tmp_path, model_path):
    corpus(tmp_path / "in", n=3)
    out = tmp_path / "out"
    cache([tmp_path / "in"], out, model_path)
    clean = tree(out)
    # truncated: no longer the file the manifest records (size, mtime): someone else's
    # now, kept and named; once moved away the unit is redone
    with open(out / "s0" / "m0.pc2", "r+b") as f:
        f.truncate(100)
    summary = cache([tmp_path / "in"], out, model_path)
    assert summary.sequences == 0 and summary.skipped == 2 and os.path.getsize(out / "s0" / "m0.pc2") == 100
    assert [os.path.basename(p) for p, _ in summary.failures] == ["m0.npz"]
    assert "not written by smplgpu" in summary.failures[0][1]
    os.unlink(out / "s0" / "m0.pc2")
    summary = cache([tmp_path / "in"], out, model_path)
    assert summary.sequences == 1 and summary.skipped == 2 and tree(out) == clean
    # altered with its size and mtime kept: still the recorded file, and only the hash tells
    path = out / "s1" / "m1.pc2"
    st = os.stat(path)
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert cache([tmp_path / "in"], out, model_path).skipped == 3
    assert cache([tmp_path / "in"], out, model_path, verify=True).sequences == 1 and tree(out) == clean


def test_a_path_spelled_another_way_is_the_same_fingerprint(tmp_path, model_path, monkeypatch):
    """A rerun from another folder, or with 'in/' for 'in', resumes: settings are what
    the paths resolve to, not their spelling (a model file keeps its name: its key)."""
    corpus(tmp_path / "in", n=2)
    assert cache([tmp_path / "in"], tmp_path / "out", model_path).sequences == 2
    monkeypatch.chdir(model_path.parent)
    assert cache([tmp_path / "in"], tmp_path / "out", model_path.name).skipped == 2
    kw = dict(count=4, shard_size=2, backend="numpy", progress=False)
    run_synth(SynthSettings(outdir=str(tmp_path / "d"), model=str(model_path), motion=str(tmp_path / "in"), **kw))
    monkeypatch.chdir(tmp_path)
    again = run_synth(SynthSettings(outdir="d", model=os.path.relpath(model_path), motion="in/", **kw))
    assert again.skipped == 2 and again.written == 0
    odd = tmp_path / os.fsdecode(b"m\xff")  # a model under a name that is not UTF-8
    odd.mkdir()
    os.symlink(model_path, odd / "small.npz")
    assert cache([tmp_path / "in"], tmp_path / "odd", odd / "small.npz").sequences == 2
    assert cache([tmp_path / "in"], tmp_path / "odd", odd).ok


def test_another_backend_is_another_fingerprint(tmp_path, model_path):
    # any backend here besides NumPy (OpenCL where it builds, else Warp's CPU device)
    other = next((b for b, _ in BACKENDS if b != "numpy"), None)
    if other is None:
        pytest.skip("only the NumPy backend runs here")
    corpus(tmp_path / "in", n=2)
    cache([tmp_path / "in"], tmp_path / "out", model_path)
    again = cache([tmp_path / "in"], tmp_path / "out", model_path, backend=other)
    assert again.sequences == 2 and again.skipped == 0
    run_synth(SynthSettings(outdir=str(tmp_path / "d"), count=4, shard_size=2, backend="numpy", progress=False))
    with pytest.raises(ValueError, match="other settings"):
        run_synth(SynthSettings(outdir=str(tmp_path / "d"), count=4, shard_size=2, backend=other,
                                progress=False))


def test_changed_kernels_are_another_fingerprint(tmp_path, model_path, monkeypatch):
    """A rerun whose kernel or backend source changed (same version string, another
    commit) redoes the outputs instead of keeping files of the old kernels beside new ones;
    the digest follows every kernel file's bytes."""
    import shutil

    from smplgpu.jobs import fingerprint
    corpus(tmp_path / "in", n=2)
    cache([tmp_path / "in"], tmp_path / "out", model_path)
    clean = tree(tmp_path / "out")
    assert cache([tmp_path / "in"], tmp_path / "out", model_path).skipped == 2
    monkeypatch.setattr(fingerprint, "code_digest", lambda: "another build")
    again = cache([tmp_path / "in"], tmp_path / "out", model_path)
    assert again.sequences == 2 and again.skipped == 0 and tree(tmp_path / "out") == clean
    monkeypatch.undo()
    kernels = tmp_path / "kernels"
    shutil.copytree(str(fingerprint.importlib.resources.files("smplgpu.kernels")), kernels)
    monkeypatch.setattr(fingerprint.importlib.resources, "files", lambda package: kernels)
    before = fingerprint.code_digest()
    (kernels / "lbs.cl").write_bytes((kernels / "lbs.cl").read_bytes() + b"\n")
    assert fingerprint.code_digest() != before


def test_a_folder_of_an_older_layout_is_refused(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "manifest.jsonl").write_text(json.dumps({"output": "s0/m0.pc2", "sha256": "x"}) + "\n")
    with pytest.raises(ValueError, match="older smplgpu"):
        cache([tmp_path / "in"], tmp_path / "out", model_path)


def test_damaged_manifest_lines_are_skipped_and_their_units_redone(tmp_path, model_path, caplog):
    corpus(tmp_path / "in", n=4)
    out = tmp_path / "out"
    cache([tmp_path / "in"], out, model_path)
    clean = tree(out)
    lines = open(out / "manifest.jsonl", "rb").read().splitlines(keepends=True)
    damaged = [b"garbage that is not json\n", b"\xff\xfe not utf-8\n", b"[" * 100000 + b"\n"]
    # keep the topology records and two units; the last kept line is torn (a kill mid-append)
    kept = [ln for ln in lines if b"topology" in ln] + [ln for ln in lines if b'"done"' in ln and b"m0" in ln]
    (out / "manifest.jsonl").write_bytes(b"".join(damaged + kept) + lines[-1][:30])
    with caplog.at_level("WARNING", logger="smplgpu"):
        summary = cache([tmp_path / "in"], out, model_path)
    assert summary.skipped == 1 and summary.sequences == 3 and tree(out) == clean
    assert caplog.text.count("damaged line") >= 3
    records = open(out / "manifest.jsonl", "rb").read().splitlines()
    parsed = 0
    for line in records[len(damaged):]:
        try:
            json.loads(line)
            parsed += 1
        except ValueError:
            assert line == lines[-1][:30]  # the torn line stays alone: nothing glued onto it
    assert parsed >= 3 + 3  # the kept records, then one per unit redone (outputs found identical are kept)
