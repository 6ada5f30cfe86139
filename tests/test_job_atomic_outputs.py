"""A job's outputs are atomic and durable: written under a temporary of the job's id,
fsynced, renamed into place and only then recorded; a job removes no file but the
temporaries of jobs that are gone (README, "What a job guarantees").
A small model keeps these fast."""
import errno
import json
import os

import job_cases
import pytest
from job_cases import cache, corpus, same_length_corpus
from outputs import leftovers

from smplgpu.core.atomic import temporary_path
from smplgpu.jobs.errors import JobError
from smplgpu.jobs.files import JobLock
from smplgpu.jobs.synth import SynthSettings, run_synth

model_path = job_cases.model_path  # the small model every test here takes: a fixture


def test_cleanup_removes_only_dead_jobs_temporaries_after_validation(tmp_path, model_path):
    corpus(tmp_path / "in", n=1)
    out = tmp_path / "out"
    out.mkdir()
    user = [out / ".tmp-notes.txt", out / ".smplgpu-tmp-mine.txt", out / "s0.tmp-x"]
    for f in user:
        f.write_text("mine")
    dead = temporary_path(str(out / "m0.pc2"), "j1-deadbeef")
    open(dead, "w").close()
    with pytest.raises(ValueError):  # an unusable model: nothing is touched
        cache([tmp_path / "in"], out, tmp_path / "missing.npz")
    assert os.path.exists(dead)
    assert cache([tmp_path / "in"], out, model_path).ok
    assert not os.path.exists(dead) and all(f.read_text() == "mine" for f in user)


def test_synth_appends_one_manifest_line_per_shard(tmp_path):
    run_synth(SynthSettings(outdir=str(tmp_path / "d"), count=30, shard_size=1, backend="numpy",
                            outputs=("joints",), progress=False))
    lines = open(tmp_path / "d" / "manifest.jsonl").read().splitlines()
    assert len(lines) == 32 and [json.loads(line)["state"] for line in lines[:2]] == ["kind", "settings"]


@pytest.mark.parametrize("fmt", ["usd", "obj", "pc2"])
def test_outputs_are_fsynced_before_the_manifest_records_them(tmp_path, model_path, monkeypatch, fmt):
    if fmt == "usd":
        pytest.importorskip("pxr")
    corpus(tmp_path / "in", n=1)
    synced = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    assert cache([tmp_path / "in"], tmp_path / "out", model_path, format=fmt).ok
    out = str(tmp_path / "out" / "s0")
    output = [p for p in synced if ".smplgpu-tmp-" in p and p.startswith(out)]
    assert output, synced  # the temporary (or each frame file in it) before the rename
    assert out in synced  # the folder, after the rename
    manifest = str(tmp_path / "out" / "manifest.jsonl")
    assert synced.index(out) < len(synced) - 1 - synced[::-1].index(manifest)


def test_a_job_on_a_parent_folder_keeps_a_live_nested_jobs_temporaries(tmp_path):
    (tmp_path / "sub").mkdir()
    inner, outer = JobLock(str(tmp_path / "sub")), JobLock(str(tmp_path))
    inner_tmp = temporary_path(str(tmp_path / "sub" / "x.pc2"), inner.id)
    outer_tmp = temporary_path(str(tmp_path / "sub" / "y.pc2"), outer.id)
    open(inner_tmp, "w").close()
    open(outer_tmp, "w").close()
    assert outer.remove_dead_temporaries() == 0 and inner.remove_dead_temporaries() == 0
    assert os.path.exists(inner_tmp) and os.path.exists(outer_tmp)
    inner.close()
    assert outer.remove_dead_temporaries() == 1 and not os.path.exists(inner_tmp)
    outer.close()


def _write_many(path, job_id, n):
    from smplgpu.core.atomic import atomic_write
    for _ in range(n):
        atomic_write(path, lambda f: f.write(b"same bytes" * 1000), job_id)


def test_workers_of_one_job_can_write_one_shared_file_at_once(tmp_path):
    """Workers of a distributed job share its id and may write a folder's topology together."""
    import multiprocessing
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_write_many, args=(str(tmp_path / "topology-x.obj"), "j1-0000abcd", 200))
             for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    assert [p.exitcode for p in procs] == [0, 0]
    assert os.listdir(tmp_path) == ["topology-x.obj"]


def test_an_interrupt_while_the_lanes_finish_aborts_only_after_they_stop(tmp_path, model_path, monkeypatch):
    """Ctrl-C while the job waits for the lanes' last batches: the outputs are aborted
    once no lane writes, so no input fails for it and no temporary is left."""
    import concurrent.futures
    import threading
    import types

    from smplgpu.formats import stream
    from smplgpu.jobs import cache as cache_job
    same_length_corpus(tmp_path / "in", n=4, frames=20)
    in_write, aborted, log = threading.Event(), threading.Event(), []
    real_write, real_abort = stream.StreamWriter.write, cache_job._Job.abort

    def write(self, frames):
        in_write.set()
        aborted.wait(0.5)  # a lane still writing when the outputs are aborted would go on here
        log.append("write after abort" if aborted.is_set() else "write")
        return real_write(self, frames)

    def abort(self):
        aborted.set()
        log.append("abort")
        return real_abort(self)

    def wait(futures, *args, **kw):
        if threading.current_thread() is threading.main_thread() and not log:
            in_write.wait(5)
            log.append("interrupt")
            raise KeyboardInterrupt
        return concurrent.futures.wait(futures, *args, **kw)

    monkeypatch.setattr(stream.StreamWriter, "write", write)
    monkeypatch.setattr(cache_job._Job, "abort", abort)
    monkeypatch.setattr(cache_job, "concurrent", types.SimpleNamespace(futures=types.SimpleNamespace(
        wait=wait, ThreadPoolExecutor=concurrent.futures.ThreadPoolExecutor)))
    with pytest.raises(KeyboardInterrupt):
        cache([tmp_path / "in"], tmp_path / "out", model_path, batch=1000, writers=2)
    assert log[0] == "interrupt" and "write after abort" not in log, log
    assert not leftovers(tmp_path / "out")


@pytest.mark.parametrize("failure", ["strict", "disk full"])
def test_a_lane_that_fails_the_job_writes_nothing_after(tmp_path, model_path, monkeypatch, failure):
    """One lane, a batch a sequence: the job stops at the first output's failure, and the
    batches already handed to the lane are not written (nor their outputs made done)."""
    from smplgpu.formats import stream
    same_length_corpus(tmp_path / "in")
    out = tmp_path / "out"
    out.mkdir()
    if failure == "strict":
        (out / "a0.pc2").write_bytes(b"the user's own file")  # never replaced: fails a0
    else:
        real_write = stream.StreamWriter.write

        def write(self, frames):
            if os.path.basename(self.tmp).endswith("a0.pc2"):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), self.tmp)
            return real_write(self, frames)

        monkeypatch.setattr(stream.StreamWriter, "write", write)
    with pytest.raises(JobError, match="a0" if failure == "strict" else "disk full"):
        cache([tmp_path / "in"], out, model_path, batch=5, writers=1, strict=True)
    assert sorted(p for p in os.listdir(out) if p.endswith(".pc2")) == (["a0.pc2"] if failure == "strict" else [])
    assert not leftovers(out)
