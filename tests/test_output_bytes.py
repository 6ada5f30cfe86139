"""The bytes of every job's outputs on fixed inputs stay as recorded (tests/output_hashes.py,
tests/data/output_hashes.json, recorded before the one-house move). What floating point
cannot change (topology and faces files; the integer, boolean and string arrays of every
.npz) is held to the record on any machine. The other bytes depend on the CPU and the
library versions as well as the code: the NumPy backend's on the CPU, Python and NumPy,
Warp's CPU device's on Warp too; each group is compared where those equal the recorded
ones, and skipped with the reason where they differ."""
import json
import os

import output_hashes
import pytest

RECORD = os.path.join(os.path.dirname(__file__), "data", "output_hashes.json")
NUMPY_MACHINE = ("cpu", "python", "numpy")  # what the NumPy backend's float bytes depend on
WARP_MACHINE = NUMPY_MACHINE + ("warp",)


@pytest.fixture(scope="module")
def record():
    with open(RECORD) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def produced(tmp_path_factory):
    return output_hashes.produce(str(tmp_path_factory.mktemp("outputs")))


def _differences(expected: dict, actual: dict) -> list:
    return [f"{k}: {'missing' if k not in actual else 'differs'}" for k in expected if actual.get(k) != expected[k]] + [
        f"{k}: not recorded" for k in actual if k not in expected]


def _machine_differs(record, keys) -> str:
    here = output_hashes.machine()
    return "; ".join(f"{k} is {here[k]!r}, recorded on {record['machine'][k]!r}"
                     for k in keys if here[k] != record["machine"][k])


def test_exact_outputs_are_as_recorded_on_any_machine(record, produced):
    """Topology, faces and every non-float array of the fit, synth, train and demo files."""
    assert _differences(record["exact"], produced["exact"]) == []


def test_numpy_backend_outputs_are_as_recorded(record, produced):
    differs = _machine_differs(record, NUMPY_MACHINE)
    if differs:
        pytest.skip(f"float bytes of the NumPy backend not compared: {differs}")
    numpy_only = lambda hashes: {k: v for k, v in hashes.items()  # noqa: E731
                                 if not k.startswith(output_hashes.WARP_JOBS)}
    assert _differences(numpy_only(record["hashes"]), numpy_only(produced["hashes"])) == []


def test_warp_cpu_outputs_are_as_recorded(record, produced):
    differs = _machine_differs(record, WARP_MACHINE)
    if differs:
        pytest.skip(f"float bytes of Warp's CPU device not compared: {differs}")
    warp_only = lambda hashes: {k: v for k, v in hashes.items()  # noqa: E731
                                if k.startswith(output_hashes.WARP_JOBS)}
    assert _differences(warp_only(record["hashes"]), warp_only(produced["hashes"])) == []
