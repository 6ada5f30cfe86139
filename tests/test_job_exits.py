"""Jobs end as promised (issue 30, items 9, 10, 11, 13, 14 and 15): a per-file failure is
named and skipped, a setting that cannot work stops once with one line and exit 2 before
the output folder is touched, long and case-colliding names fail alone and named, Ctrl-C
is one line and exit 130, and the disk-full line estimates only what is left to write.
Through the command line only."""
import os
import re
import resource
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import run_cli

import smplgpu


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "smplgpu", *map(str, args)], capture_output=True, text=True,
                          **kw)


def write_motion(path, seed=0, frames=4, width=156):
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez(path, poses=rng.normal(0, 0.3, (frames, width)), trans=rng.normal(0, 0.5, (frames, 3)),
             betas=rng.normal(0, 1, 16), gender=np.array("male"), mocap_framerate=np.array(30.0))
    return path


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "small.npz"
    smplgpu.synthetic_model(n_verts=200, n_joints=52, n_betas=16, seed=4).save_npz(path)
    return path


# --- 9: one unmappable motion file among synth's ---------------------------------------

def _wide_poses(path):
    write_motion(path, width=216)  # 72 joints: no body model of the project maps it


def _no_frames(path):
    np.save(path.with_suffix(".npy"), np.zeros((0, 72), np.float32))


@pytest.mark.parametrize("make_bad", [_wide_poses, _no_frames], ids=["216-wide poses", "0-frame npy"])
def test_synth_names_and_skips_an_unmappable_motion_file(capsys, tmp_path, make_bad):
    for i in range(2):
        write_motion(tmp_path / "motion" / f"good{i}.npz", seed=i, frames=8)
    make_bad(tmp_path / "motion" / "bad.npz")
    out = tmp_path / "out"
    rc, said = run_cli(capsys, "synth", "-o", out, "--count", "10", "--shard-size", "10", "--motion",
                   tmp_path / "motion", "--backend", "numpy", "-q")
    assert rc == 0, said
    assert "bad.np" in said, said  # the skipped file is named
    assert [f for f in os.listdir(out) if f.endswith(".npz")] == ["shard_00000.npz"]


# --- 10: a Ray address that cannot be reached -------------------------------------------

def test_unreachable_ray_address_stops_in_one_line_before_the_folder_is_touched(tmp_path):
    out = tmp_path / "out"
    started = time.monotonic()
    try:  # 10.255.255.1 is unroutable: a connect there waits for its timeout
        r = cli("synth", "-o", out, "--count", "10", "--backend", "numpy", "-q", "--ray", "10.255.255.1:6379",
                "--ray-timeout", "2", timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail("the job still waits for the Ray cluster after 30 s")
    assert r.returncode == 2, r.stderr
    assert "10.255.255.1" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not os.path.exists(out)
    assert time.monotonic() - started < 20


# --- 11: fit on a device that does not exist --------------------------------------------

def test_fit_on_a_bogus_device_stops_once_with_exit_2(capsys, tmp_path, small_model):
    for i in range(2):
        write_motion(tmp_path / "in" / f"m{i}.npz", seed=i)
    base = ["--model", small_model, "-q"]
    assert run_cli(capsys, "cache", tmp_path / "in", "-o", tmp_path / "caches", "--backend", "numpy", *base)[0] == 0
    rc, said = run_cli(capsys, "fit", tmp_path / "caches", "-o", tmp_path / "fits", "--device", "bogus", *base)
    assert rc == 2, said
    assert "bogus" in said and len(said.strip().splitlines()) == 1, said


# --- 13: names near NAME_MAX (one past it already fails its input, named) -------------

# A job's temporary is ".smplgpu-tmp-j<pid>-<8 hex>." + the name (25 bytes and the pid's
# digits), and atomic_write's adds "p<pid>.": with a pid of 3 digits or more, names 27 bytes
# short of NAME_MAX (a streamed cache) and 30 short (a fit's .npz) still overflow.

def test_a_cache_name_27_bytes_short_of_name_max_is_written(capsys, tmp_path, small_model):
    stem = "w" * (os.pathconf(tmp_path, "PC_NAME_MAX") - 27 - len(".pc2"))
    write_motion(tmp_path / "in" / f"{stem}.npz")
    rc, said = run_cli(capsys, "cache", tmp_path / "in", "-o", tmp_path / "out", "--model", small_model,
                   "--backend", "numpy", "-q")
    assert rc == 0, said
    assert os.path.getsize(tmp_path / "out" / f"{stem}.pc2") > 0


def test_a_fit_name_30_bytes_short_of_name_max_is_written(capsys, tmp_path, small_model):
    stem = "w" * (os.pathconf(tmp_path, "PC_NAME_MAX") - 30 - len(".npz"))
    write_motion(tmp_path / "in" / "short.npz")
    base = ["--model", small_model, "--backend", "numpy", "-q"]
    assert run_cli(capsys, "cache", tmp_path / "in", "-o", tmp_path / "caches", "--format", "npy", *base)[0] == 0
    os.rename(tmp_path / "caches" / "short.npy", tmp_path / "caches" / f"{stem}.npy")
    rc, said = run_cli(capsys, "fit", tmp_path / "caches", "-o", tmp_path / "fits", "--iterations", "0", *base)
    assert rc == 0, said
    assert os.path.getsize(tmp_path / "fits" / f"{stem}.npz") > 0


def test_an_output_name_longer_than_name_max_fails_its_input_named(capsys, tmp_path, small_model):
    stem = "w" * (os.pathconf(tmp_path, "PC_NAME_MAX") - len(".npz"))  # its .obj.d is 2 bytes too long
    write_motion(tmp_path / "in" / f"{stem}.npz")
    write_motion(tmp_path / "in" / "short.npz", seed=1)
    out = tmp_path / "out"
    rc, said = run_cli(capsys, "cache", tmp_path / "in", "-o", out, "--model", small_model, "--backend", "numpy",
                   "-q", "--format", "obj")
    assert rc == 1 and "1 failed" in said and f"{stem}.npz" in said and "longer than" in said, said
    assert os.path.isdir(out / "short.obj.d")


def test_a_dead_jobs_shortened_temporary_is_removed(capsys, tmp_path, small_model):
    from smplgpu.core.atomic import TEMPORARY_NAME, temporary_path

    stem = "w" * (os.pathconf(tmp_path, "PC_NAME_MAX") - 10 - len(".pc2"))
    write_motion(tmp_path / "in" / f"{stem}.npz")
    out = tmp_path / "out"
    dead = temporary_path(str(out / f"{stem}.pc2"), "j1-0000dead")  # no lock of job j1-0000dead: it is gone
    name = os.path.basename(dead)
    assert TEMPORARY_NAME.match(name) and len(name) < 80
    os.makedirs(out)
    with open(dead, "wb") as f:
        f.write(b"half a cache")
    rc, said = run_cli(capsys, "cache", tmp_path / "in", "-o", out, "--model", small_model, "--backend", "numpy",
                   "-q")
    assert rc == 0, said
    assert not os.path.exists(dead)


# --- 14: outputs that differ only in case ------------------------------------------------

def test_outputs_differing_only_in_case_fail_the_second_input_named(capsys, tmp_path, small_model):
    # on macOS or Windows both would be one file: the check holds on every file system
    write_motion(tmp_path / "in" / "Walk.npz", seed=0)
    write_motion(tmp_path / "in" / "walk.npz", seed=1)
    out = tmp_path / "out"
    rc, said = run_cli(capsys, "cache", tmp_path / "in", "-o", out, "--model", small_model, "--backend", "numpy",
                   "-q")
    assert rc == 1 and "1 failed" in said, said
    assert re.search(r"[Ww]alk\.npz", said), said
    assert len([f for f in os.listdir(out) if f.lower() == "walk.pc2"]) == 1


def test_an_output_differing_only_in_case_from_a_recorded_one_fails_named(capsys, tmp_path, small_model):
    write_motion(tmp_path / "in" / "Walk.npz", seed=0)
    out = tmp_path / "out"
    base = ["--model", small_model, "--backend", "numpy", "-q"]
    assert run_cli(capsys, "cache", tmp_path / "in", "-o", out, *base)[0] == 0
    os.rename(tmp_path / "in" / "Walk.npz", tmp_path / "in" / "walk.npz")
    before = (out / "Walk.pc2").read_bytes()
    rc, said = run_cli(capsys, "cache", tmp_path / "in", "-o", out, *base)
    assert rc == 1 and "walk.npz" in said and "only in case" in said, said
    assert (out / "Walk.pc2").read_bytes() == before and not (out / "walk.pc2").exists()


def test_demo_never_replaces_a_users_picture(capsys, tmp_path, monkeypatch):
    # a reader that refuses every motion ends the demo after its motion files, fast
    def refuse(path):
        raise ValueError("stopped by the test after the demo's motion files")

    monkeypatch.setitem(smplgpu.formats.motion.READERS, ".npz", refuse)
    out = tmp_path / "demo"
    (out / "motion").mkdir(parents=True)
    (out / "motion" / "walk_000.npz").write_bytes(b"a user's own file")  # there before any demo
    rc, said = run_cli(capsys, "demo", "-o", out, "--backend", "numpy", "-q")
    assert (out / "motion" / "walk_000.npz").read_bytes() == b"a user's own file"
    assert rc == 2 and "walk_000.npz" in said, said


# --- 15: Ctrl-C, the disk-full estimate, synth --writers 0 -------------------------------

def test_ctrl_c_prints_one_line_and_exits_130(tmp_path, small_model):
    for i in range(60):
        write_motion(tmp_path / "in" / f"m{i:02d}.npz", seed=i, frames=300)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "smplgpu", "cache", str(tmp_path / "in"), "-o", str(out),
                             "--model", str(small_model), "--backend", "numpy", "--batch", "16", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        if (out / "manifest.jsonl").exists() and (out / "manifest.jsonl").read_text().count("\n") >= 2:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the job finished before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_disk_full_estimate_counts_only_outputs_still_to_write(tmp_path):
    # the free body (13,380 vertices): a 10-frame cache is 1.5 MiB, the 160-frame one 24.5 MiB
    n_verts = smplgpu.load_model("default").n_verts
    for i in range(3):
        write_motion(tmp_path / "in" / f"a{i}.npz", seed=i, frames=10)
    write_motion(tmp_path / "in" / "z_long.npz", seed=9, frames=160)
    limit = 20 * n_verts * 12  # every short cache fits, the long one does not
    r = cli("cache", tmp_path / "in", "-o", tmp_path / "out", "--backend", "numpy", "-q", "--writers", "1",
            preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    assert r.returncode == 2, r.stderr
    need = re.search(r"need about (\d+) MiB", r.stderr)
    assert need, r.stderr
    # what is left: the inputs whose cache is not there (each is renamed into place whole)
    frames = {"a0": 10, "a1": 10, "a2": 10, "z_long": 160}
    left = sum(n for name, n in frames.items() if not (tmp_path / "out" / f"{name}.pc2").exists())
    assert left < sum(frames.values()), "no cache was written before the limit"
    assert abs(int(need.group(1)) - left * n_verts * 3 * 4 / 2**20) <= 1, r.stderr


def test_synth_refuses_zero_writers_by_name(capsys, tmp_path):
    rc, said = run_cli(capsys, "synth", "-o", tmp_path / "out", "--count", "10", "--backend", "numpy", "-q",
                   "--writers", "0")
    assert rc == 2 and "--writers" in said, said
    assert not os.path.exists(tmp_path / "out")


@pytest.mark.parametrize("timeout", ["0", "nan", "-1"])
def test_a_ray_timeout_out_of_range_is_refused_by_name(capsys, tmp_path, timeout):
    rc, said = run_cli(capsys, "synth", "-o", tmp_path / "out", "--count", "10", "--backend", "numpy", "-q",
                   "--ray", "10.255.255.1:6379", "--ray-timeout", timeout)
    assert rc == 2 and "--ray-timeout" in said, said
    assert not os.path.exists(tmp_path / "out")


def test_synth_with_no_usable_motion_file_stops_with_exit_2(capsys, tmp_path):
    _wide_poses(tmp_path / "motion" / "wide.npz")
    _no_frames(tmp_path / "motion" / "empty.npz")
    rc, said = run_cli(capsys, "synth", "-o", tmp_path / "out", "--count", "10", "--motion", tmp_path / "motion",
                   "--backend", "numpy", "-q")
    assert rc == 2, said
    errors = [line for line in said.splitlines() if ": error: " in line]
    assert len(errors) == 1 and "no usable motion file" in errors[0], said
    assert "wide.npz" in said and "empty.npy" in said, said  # each skipped file named


def test_quiet_keeps_warps_module_lines_off_stdout(tmp_path, small_model):
    # stdout of `-q` is the summary alone (a pipe's input): Warp's "Module ... load on
    # device" INFO lines are held back for the command, its CUDA/driver warnings stay on stderr
    pytest.importorskip("warp")
    motion = write_motion(str(tmp_path / "in" / "walk.npz"))
    run = cli("cache", motion, "-o", tmp_path / "out", "--model", small_model, "--backend", "warp",
              "--device", "cpu", "-q", timeout=300)
    assert run.returncode == 0, run.stderr
    assert "Module" not in run.stdout and "Warp" not in run.stdout, run.stdout
    assert run.stdout.startswith("1 sequences"), run.stdout


@pytest.mark.parametrize("command", ["cache", "fit", "synth"])
def test_a_missing_model_is_named_by_its_option(capsys, tmp_path, command):
    motion = write_motion(str(tmp_path / "in" / "walk.npz"))
    args = {"cache": ["cache", motion], "fit": ["fit", motion], "synth": ["synth", "--count", "2"]}[command]
    rc, out = run_cli(capsys, *args, "-o", tmp_path / "out", "--model", tmp_path / "nonexist", "-q")
    assert rc == 2 and "--model" in out and "nonexist" in out and "path_or_name" not in out, out
