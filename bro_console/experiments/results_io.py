"""The study's files: one JSON per finished unit (``trials/<key>.json``), merged into ``steps.csv``.

Every file is written atomically (a temporary file in the same folder, then ``os.replace``), so an
interrupted run leaves either the whole file or none; a resumed run skips the units whose file exists.
``experiment.json`` pins the study (config and classifier, with the sha256 of the weights file): resuming
into a folder that holds a different study, or the same study with other weights, is refused rather than
mixing results.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

from bro_console.experiments.config import ClassifierSource, ExperimentConfig, TrialUnit
from bro_console.experiments.trial import COLUMNS, StepRow, TrialResult, upgrade_row

TRIALS_DIR = "trials"
STEPS_CSV = "steps.csv"
STUDY_JSON = "experiment.json"


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see the old file or the whole new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "w", encoding="utf-8", newline="") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are meant to be read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def pin_study(out: Path, config: ExperimentConfig, source: ClassifierSource) -> None:
    """Write ``experiment.json``, or check that the one there describes the same study.

    Raises:
        ValueError: ``out`` holds results of a different study (other settings, classifier or weights file).
    """
    classifier = source.record()
    study = {"config": config.to_json(), "classifier": classifier}
    path = out / STUDY_JSON
    if path.is_file():
        stored = json.loads(path.read_text())
        # Compared as configs, so that a study stored before a field existed reads with that field's
        # meaning then (ExperimentConfig.from_json); a study pinned before the weights' sha256 was, by the rest.
        if "sha256" not in stored["classifier"]:
            classifier.pop("sha256")
        if ExperimentConfig.from_json(stored["config"]) != config or stored["classifier"] != classifier:
            raise ValueError(f"out: {out} holds a different study ({path}); use another --out to start a new one")
        return
    write_atomic(path, json.dumps(study, indent=2, sort_keys=True) + "\n")


def read_study_config(out: Path) -> ExperimentConfig:
    """The study pinned in ``out/experiment.json``.

    Raises:
        FileNotFoundError: ``out`` holds no study.
    """
    path = out / STUDY_JSON
    if not path.is_file():
        raise FileNotFoundError(f"no study in {out} (no {STUDY_JSON})")
    return ExperimentConfig.from_json(json.loads(path.read_text())["config"])


def trial_path(out: Path, unit: TrialUnit) -> Path:
    return out / TRIALS_DIR / f"{unit.key}.json"


def save_trial(out: Path, unit: TrialUnit, result: TrialResult) -> None:
    write_atomic(trial_path(out, unit), json.dumps(result.to_json(), allow_nan=False) + "\n")


def load_trials(out: Path, units: Sequence[TrialUnit]) -> dict[str, TrialResult]:
    """The finished units among ``units``, by key."""
    results = {}
    for unit in units:
        path = trial_path(out, unit)
        if path.is_file():
            results[unit.key] = TrialResult.from_json(json.loads(path.read_text()))
    return results


def _cell(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return value


def write_steps_csv(path: Path, rows: Sequence[StepRow]) -> None:
    """``steps.csv``: one row per (scene, trial, method, step), columns :data:`COLUMNS`, NaN as empty."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in rows:
        writer.writerow([_cell(getattr(row, column)) for column in COLUMNS])
    write_atomic(path, buffer.getvalue())


def read_steps_csv(path: Path) -> list[StepRow]:
    """Inverse of :func:`write_steps_csv` (a CSV written before issue 16 is read through
    :func:`~bro_console.experiments.trial.upgrade_row`)."""
    parse = {"int": int, "float": float, "str": str}
    types = {f.name: parse[str(f.type)] for f in fields(StepRow)}
    with path.open(newline="") as file:
        return [
            StepRow(**upgrade_row({k: (math.nan if v == "" else types[k](v)) for k, v in record.items()}))
            for record in csv.DictReader(file)
        ]
