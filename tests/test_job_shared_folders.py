"""Two jobs on one folder share the work: unit locks, jobs of other kinds or settings,
units held by another job (README, "What a job guarantees").
A small model keeps these fast."""
import json
import os
import subprocess
import sys

import job_cases
import pytest
from job_cases import cache, corpus, same_length_corpus
from outputs import leftovers, tree

from smplgpu.core.atomic import temporary_path
from smplgpu.jobs import dataset
from smplgpu.jobs.files import JobLock
from smplgpu.jobs.synth import SynthSettings, run_synth

model_path = job_cases.model_path  # the small model every test here takes: a fixture


def test_unit_locks_exclude_and_live_jobs_temporaries_survive(tmp_path):
    a, b = JobLock(str(tmp_path)), JobLock(str(tmp_path))
    assert a.claim("x.pc2") and not b.claim("x.pc2") and b.claim("y.pc2")
    live = temporary_path(str(tmp_path / "x.pc2"), a.id)
    open(live, "wb").close()
    assert b.remove_dead_temporaries() == 0 and os.path.exists(live)  # a is alive
    a.close()
    assert b.claim("x.pc2")  # released with its job
    open(live, "wb").close()  # as if a had been killed with it half-written
    assert b.remove_dead_temporaries() == 1 and not os.path.exists(live)
    b.close()


def test_a_killed_jobs_unit_locks_go_and_held_ones_stay(tmp_path):
    a, b = JobLock(str(tmp_path)), JobLock(str(tmp_path))
    assert a.claim("held.pc2") and b.claim("mine.pc2")
    # a job killed after its manifest record and before its release leaves its unit's lock
    # file with no holder; a resumed job that finds the unit done never claims it again
    killed = os.path.join(b.lock_dir, "unit-" + "0" * 24 + ".lock")
    open(killed, "wb").close()
    b.remove_dead_temporaries()
    assert not os.path.exists(killed)
    assert sorted(os.listdir(b.lock_dir)) == sorted(
        [os.path.basename(a._unit_path("held.pc2")), os.path.basename(b._unit_path("mine.pc2")),
         f"job-{a.id}.lock", f"job-{b.id}.lock"])
    assert not a.claim("mine.pc2") and not b.claim("held.pc2")  # both claims still hold
    a.close()
    b.close()
    assert os.listdir(b.lock_dir) == []


def test_two_cache_jobs_on_one_folder_share_the_work(tmp_path, model_path):
    inputs = corpus(tmp_path / "in", n=24)
    cache([tmp_path / "in"], tmp_path / "clean", model_path)
    args = ["cache", tmp_path / "in", "-o", tmp_path / "shared", "--model", model_path, "--backend", "numpy",
            "--batch", "4", "-q"]
    procs = [subprocess.Popen([sys.executable, "-m", "smplgpu", *map(str, args)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
    assert [r[2] for r in results] == [0, 0], results
    assert tree(tmp_path / "shared") == tree(tmp_path / "clean")
    assert not leftovers(tmp_path / "shared")
    done = [json.loads(line) for line in open(tmp_path / "shared" / "manifest.jsonl")]
    done = [r["unit"] for r in done if r["state"] == "done" and r.get("kind") != "topology"]
    assert sorted(done) == sorted(set(done)) and len(done) == len(inputs)  # each unit computed once


def test_split_synth_runs_share_one_folder(tmp_path):
    kw = dict(count=40, shard_size=10, backend="numpy", progress=False)
    run_synth(SynthSettings(outdir=str(tmp_path / "clean"), **kw))
    run_synth(SynthSettings(outdir=str(tmp_path / "split"), **kw), shards=[0, 2])
    run_synth(SynthSettings(outdir=str(tmp_path / "split"), **kw), shards=[1, 2, 3])
    assert tree(tmp_path / "split") == tree(tmp_path / "clean")
    assert len(dataset.open(tmp_path / "split")) == 40


def test_jobs_of_other_kinds_do_not_share_a_folder(tmp_path, model_path):
    run_synth(SynthSettings(outdir=str(tmp_path / "d"), count=2, shard_size=2, backend="numpy", progress=False))
    corpus(tmp_path / "in", n=1)
    with pytest.raises(ValueError, match="output of `smplgpu synth`"):
        cache([tmp_path / "in"], tmp_path / "d", model_path)


def test_jobs_of_other_kinds_started_at_once_on_a_new_folder_do_not_share_it(tmp_path):
    """Each saw no manifest yet: the first to open it claims the folder before writing."""
    from smplgpu.jobs.manifest import Manifest
    first = Manifest(str(tmp_path), "cache")
    with pytest.raises(ValueError, match="output of `smplgpu cache`"):
        Manifest(str(tmp_path), "fit")
    first.close()
    Manifest(str(tmp_path), "cache").close()  # a job of its kind shares it


def test_synth_jobs_of_other_settings_started_at_once_on_a_new_folder_do_not_share_it(tmp_path):
    """Each saw no settings record yet: the second to record its settings sees the first's."""
    from smplgpu.jobs.manifest import Manifest
    from smplgpu.jobs.synth import _settings_record
    d = str(tmp_path)
    first, second = Manifest(d, "synth"), Manifest(d, "synth")
    _settings_record(first, SynthSettings(outdir=d, count=10), "fp-a", d, ["neutral"])
    with pytest.raises(ValueError, match="made with other settings"):
        _settings_record(second, SynthSettings(outdir=d, count=20), "fp-b", d, ["neutral"])
    _settings_record(second, SynthSettings(outdir=d, count=10), "fp-a", d, ["neutral"])  # the same: shared
    first.close()
    second.close()
    assert [json.loads(line)["unit"] for line in open(os.path.join(d, "manifest.jsonl"))] == [
        ".smplgpu-job", "settings"]


def test_a_unit_held_by_another_job_is_finished_before_exit(tmp_path, model_path):
    import threading
    corpus(tmp_path / "in", n=2)
    out = tmp_path / "out"
    out.mkdir()
    other = JobLock(str(out))
    assert other.claim(os.path.join("s0", "m0.pc2"))
    threading.Timer(1.0, other.close).start()  # it dies without doing the unit
    summary = cache([tmp_path / "in"], out, model_path)
    assert summary.ok and summary.sequences == 2 and (out / "s0" / "m0.pc2").exists()


def test_write_time_of_rounds_is_each_rounds_own(tmp_path, model_path, monkeypatch):
    """A unit held by another job is done in a second round; the lanes' time of the first
    round is not counted again in the second."""
    import threading
    import time

    from smplgpu.jobs import cache as cache_job
    same_length_corpus(tmp_path / "in", n=2)
    out = tmp_path / "out"
    out.mkdir()
    other = JobLock(str(out))
    assert other.claim("a0.pc2")
    threading.Timer(0.5, other.close).start()
    real, took = cache_job._Job._write_lane, []

    def slow(self, segments, vertices):
        t0 = time.perf_counter()
        time.sleep(0.3)  # more than the timing's noise
        try:
            return real(self, segments, vertices)
        finally:
            took.append(time.perf_counter() - t0)

    monkeypatch.setattr(cache_job._Job, "_write_lane", slow)
    summary = cache([tmp_path / "in"], out, model_path, batch=1000, writers=1)
    assert summary.ok and summary.sequences == 2
    assert len(took) == 2 and abs(summary.stages["write (summed over lanes)"] - sum(took)) < 0.1, \
        (summary.stages, took)
