"""A calibration file from elsewhere cannot hurt the tool (issue 24): deep nesting and huge files are refused
with one CalibrationError line before they are parsed, and a fuzz of mutated valid files (structure and
bytes) only ever loads or raises CalibrationError, within bounded memory."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fuzzing import byte_mutations, fuzz, json_mutation
from test_registration_file import truth_and_inputs

from bro_console.registration.calibration import (
    MAX_FILE_BYTES,
    CalibrationError,
    load_registration,
    registration_json,
    save_registration,
    solve_registration,
)

N_CASES = 150


@pytest.fixture(scope="module")
def valid():
    _, _, inputs = truth_and_inputs(3, wrong=(2,))
    return solve_registration(inputs, arm="PSM1", camera_serial="42", created="2026-01-02T03:04:05+00:00")


def test_a_deep_or_huge_calibration_is_one_line_not_a_recursion_error(tmp_path, valid):
    path = tmp_path / "calibration.json"
    content = registration_json(valid)
    content["inputs"]["tip_poses_arm"] = "@"
    path.write_text(json.dumps(content).replace('"@"', "[" * 100000 + "]" * 100000))
    with pytest.raises(CalibrationError, match="nests JSON 100002 levels deep; the limit is 32"):
        load_registration(path)
    path.write_text(json.dumps({**registration_json(valid), "pad": "x" * MAX_FILE_BYTES}))
    with pytest.raises(CalibrationError, match=f"the limit is {MAX_FILE_BYTES}"):
        load_registration(path)


def test_fuzz_calibration_files(tmp_path, valid):
    """Mutated registration files: loaded or refused with one CalibrationError line; under 32 MB."""
    path = tmp_path / "calibration.json"
    save_registration(valid, path)
    content, text = registration_json(valid), path.read_bytes()
    work = tmp_path / "work"
    work.mkdir()
    target = work / "calibration.json"
    rng = np.random.default_rng(15)

    def cases():
        for number in range(N_CASES):
            if number % 3:
                description, mutated = json_mutation(content, rng)
                target.write_text(mutated)
            else:
                description, data = byte_mutations(text, rng)
                target.write_bytes(data)
            yield f"case {number} ({description})", lambda: load_registration(target)

    result = fuzz("calibration", cases(), CalibrationError, watched=work, max_peak_bytes=32 * 2**20)
    assert result.cases == N_CASES and result.refused > 40 and result.accepted > 5
