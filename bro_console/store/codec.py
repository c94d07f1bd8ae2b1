"""Bit-exact encoding of arrays as npz blobs, and of a :class:`StepRecord` as one ``steps`` row.

Arrays keep dtype, shape and every bit. An exactly symmetric square matrix named in ``symmetric``
(the SBHM precision, Sigma_f) is stored as its upper triangle and mirrored back on load, which halves
the largest blobs; "exactly" is tested on the raw bits, so -0.0 and 0.0 are never confused.

A record's typed per-step details (``executed``, ``visible``, ``cut``, ``truth``, ...) are stored as npz
members of the step's array blob. Sessions written before these fields were typed stored the same arrays
as ``extras.<name>`` members (``extras.executed_q_star`` / ``extras.executed_plane`` for ``executed``);
:func:`record_from_row` reads both names.
"""

from __future__ import annotations

import io
import json
import struct
import zipfile
import zlib
from typing import Any

import numpy as np

from bro_console.records import (
    ExecutedRetraction,
    LabelCounts,
    OperatorDecision,
    Proposal,
    RetractionChoice,
    StepMetrics,
    StepRecord,
)
from bro_console.untrusted import check_npy_header, parse_json

_TRIU = "~triu"
SYMMETRIC_KEYS = frozenset({"sigma_f", "precision"})


class CorruptBlobError(ValueError):
    """A stored blob could not be decoded (the database file was damaged or written by other code)."""


def _exactly_symmetric(matrix: np.ndarray) -> bool:
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1] or matrix.dtype.kind not in "fiu":
        return False
    bits = matrix.view(f"u{matrix.dtype.itemsize}")
    return bool(np.array_equal(bits, np.ascontiguousarray(bits.T)))


def pack_arrays(arrays: dict[str, np.ndarray], *, compress: bool = False) -> bytes:
    """npz bytes of ``arrays`` (keys must not contain '/'); symmetric matrices in SYMMETRIC_KEYS packed."""
    stored: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        array = np.asarray(value)
        if key in SYMMETRIC_KEYS and _exactly_symmetric(array):
            stored[key + _TRIU] = array[np.triu_indices(array.shape[0])]
        else:
            stored[key] = array
    buffer = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buffer, **stored)  # type: ignore[arg-type]
    return buffer.getvalue()


MAX_ARRAY_BYTES = 512 * 2**20
"""Most bytes a stored blob may decode to (the npz members' sizes, checked before any is inflated)."""

_DEFLATE_MAX_RATIO = 1032
"""deflate cannot expand data more than about 1032:1, so a member claiming more is a forged header."""


def _member_arrays(archive: zipfile.ZipFile, max_bytes: int) -> dict[str, np.ndarray]:
    """The arrays of an npz, every member's declared size checked before it is read (see :func:`unpack_arrays`)."""
    infos = archive.infolist()
    if (total := sum(info.file_size for info in infos)) > max_bytes:
        raise CorruptBlobError(f"stored array blob declares {total} bytes; the limit is {max_bytes}")
    stored: dict[str, np.ndarray] = {}
    for info in infos:
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED) or not info.filename.endswith(".npy"):
            raise CorruptBlobError(f"stored array blob has a member {info.filename[:80]!r} that is not a plain .npy")
        ratio_limit = 1 if info.compress_type == zipfile.ZIP_STORED else _DEFLATE_MAX_RATIO
        if info.file_size > ratio_limit * info.compress_size + 1024:
            raise CorruptBlobError(f"stored array blob member {info.filename[:80]!r} declares {info.file_size} bytes "
                                   f"from {info.compress_size}")
        key = info.filename[: -len(".npy")]
        if key in stored:
            raise CorruptBlobError(f"stored array blob has two members {key[:80]!r}")
        with archive.open(info) as member:
            check_npy_header(member, info.file_size, f"stored array {key[:80]!r}")
            stored[key] = np.lib.format.read_array(member, allow_pickle=False)
    return stored


def unpack_arrays(blob: bytes, *, max_bytes: int = MAX_ARRAY_BYTES) -> dict[str, np.ndarray]:
    """Inverse of :func:`pack_arrays`; CorruptBlobError if ``blob`` is not such an npz, or declares more than
    ``max_bytes`` (checked on the zip directory and each array's header before anything is inflated)."""
    if not isinstance(blob, bytes):
        raise CorruptBlobError(f"stored array blob is {type(blob).__name__}, not bytes")
    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as archive:
            stored = _member_arrays(archive, max_bytes)
    except CorruptBlobError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error, struct.error, NotImplementedError,
            KeyError, IndexError, OverflowError) as error:
        raise CorruptBlobError(f"stored array blob is corrupt: {error}") from None
    arrays: dict[str, np.ndarray] = {}
    for key, value in stored.items():
        if key.endswith(_TRIU):
            n = int(round((np.sqrt(8 * len(value) + 1) - 1) / 2))
            if value.ndim != 1 or n * (n + 1) // 2 != len(value):
                raise CorruptBlobError(f"stored triangle {key[:80]!r} has {value.shape} values, not n(n+1)/2")
            rows, cols = np.triu_indices(n)
            matrix = np.empty((n, n), dtype=value.dtype)
            matrix[rows, cols] = value
            matrix[cols, rows] = value
            arrays[key[: -len(_TRIU)]] = matrix
        else:
            arrays[key] = value
    return arrays


def state_arrays(state: dict[str, np.ndarray | float | int]) -> dict[str, np.ndarray]:
    """An ``SBHM.to_dict()``-like state as arrays (numbers become 0-d arrays)."""
    return {key: np.asarray(value) for key, value in state.items()}


def state_from_arrays(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray | float | int]:
    """Inverse of :func:`state_arrays`: 0-d arrays back to Python numbers."""
    return {key: (value.item() if value.ndim == 0 else value) for key, value in arrays.items()}


def step_arrays(record: StepRecord) -> dict[str, np.ndarray]:
    """The record's arrays (all but the SBHM state) under flat npz names."""
    arrays = {
        "cloud": record.cloud,
        "probabilities": record.probabilities,
        "observations.points": record.observations.points,
        "observations.ones": record.observations.ones,
        "observations.total": record.observations.total,
        "mu_f": record.mu_f,
        "sigma_f": record.sigma_f,
        "proposal.incision_indices": record.proposal.incision_indices,
    }
    if record.cloud_colors is not None:
        arrays["cloud_colors"] = record.cloud_colors
    for name in _DETAIL_ARRAYS:
        value = getattr(record, name)
        if value is not None:
            arrays[name] = value
    if record.executed is not None:
        arrays["executed.q_star"] = np.array([record.executed.q_star_index], np.int64)
        arrays["executed.plane"] = record.executed.plane
        arrays["executed.performed"] = np.array([record.executed.performed])
    if record.planned is not None:
        arrays["planned.q_star"] = np.array([record.planned.q_star_index], np.int64)
        arrays["planned.plane"] = record.planned.plane
    if record.executed_incision is not None:
        arrays["executed.incision"] = record.executed_incision
    if record.em_iterations is not None:
        arrays["em_iterations"] = np.array([record.em_iterations], np.int64)
    if record.q_star_exposed is not None:
        arrays["executed.q_star_exposed"] = np.array([record.q_star_exposed])
    if record.exposure_failures is not None:
        arrays["exposure.failures"] = record.exposure_failures
    return arrays


_DETAIL_ARRAYS = ("visible", "cut", "acquisition_values", "truth", "truth_visible")


def _detail(arrays: dict[str, np.ndarray], name: str, legacy: str | None = None) -> np.ndarray | None:
    """The array ``name``, or its pre-typed-record name ``extras.<legacy or name>``, or None."""
    if name in arrays:
        return arrays[name]
    return arrays.get(f"extras.{legacy or name}")


def _planned(arrays: dict[str, np.ndarray]) -> RetractionChoice | None:
    if "planned.q_star" not in arrays:
        return None
    return RetractionChoice(int(arrays["planned.q_star"][0]), arrays["planned.plane"])


def _executed(arrays: dict[str, np.ndarray]) -> ExecutedRetraction | None:
    q_star = _detail(arrays, "executed.q_star", "executed_q_star")
    plane = _detail(arrays, "executed.plane", "executed_plane")
    if q_star is None or plane is None:
        return None
    performed = arrays.get("executed.performed")
    return ExecutedRetraction(int(q_star[0]), plane, True if performed is None else bool(performed[0]))


def step_details(record: StepRecord) -> dict[str, Any]:
    """What the step did, under explicit names (JSON): the retraction the planner proposed (what the operator
    was first shown), the one executed, the incision proposed and the one executed, and the proposal for
    the next step."""
    def retraction(choice: RetractionChoice | None) -> dict[str, Any] | None:
        return None if choice is None else {"q_star": choice.q_star_index, "plane": choice.plane.tolist()}

    executed = retraction(record.executed)
    if executed is not None and record.executed is not None:
        executed["performed"] = record.executed.performed
        executed["q_star_exposed"] = record.q_star_exposed
    plane = record.proposal.plane
    return {
        "planned_retraction": retraction(record.planned),
        "executed_retraction": executed,
        "proposed_incision": record.proposal.incision_indices.tolist(),
        "executed_incision": None if record.executed_incision is None else record.executed_incision.tolist(),
        "next_proposal": None if plane is None else {"q_star": record.proposal.acquisition_index,
                                                     "plane": plane.tolist()},
    }


def step_row(record: StepRecord, *, compress: bool = False) -> dict[str, Any]:
    """Column values of the ``steps`` row for ``record`` (see the schema in ``session_store``)."""
    plane = record.proposal.plane
    metrics = record.metrics
    return {
        "step_index": record.index,
        "created_s": record.created_s,
        "acquisition_index": record.proposal.acquisition_index,
        "plane_a": None if plane is None else float(plane[0]),
        "plane_b": None if plane is None else float(plane[1]),
        "plane_c": None if plane is None else float(plane[2]),
        "n_points": len(record.cloud),
        "n_candidates": len(record.proposal.incision_indices),
        "decisions": json.dumps([d.to_json() for d in record.decisions], allow_nan=False),
        "timings": json.dumps(record.timings_s, allow_nan=False),
        "driver_state": json.dumps(record.driver_state, allow_nan=False),
        "rng_state": json.dumps(record.rng_state, allow_nan=False),
        "auprc": metrics.auprc,
        "discs_left": metrics.discs_left,
        "incision_accuracy": metrics.incision_accuracy,
        "incision_accuracy_any_disc": metrics.incision_accuracy_any_disc,
        "acquisition": record.acquisition,
        "details": json.dumps(step_details(record), allow_nan=False),
        "arrays": pack_arrays(step_arrays(record), compress=compress),
        "sbhm": pack_arrays(state_arrays(record.sbhm_state), compress=compress),
    }


def record_from_row(row: dict[str, Any], what: str = "step") -> StepRecord:
    """Rebuild the :class:`StepRecord` stored in ``row`` (a mapping of the ``steps`` columns); ``what`` names
    the row in errors. Its JSON columns are parsed with size and depth limits (:func:`parse_json`)."""
    def parsed(column: str) -> Any:
        return parse_json(row[column], f"{what} {column}")

    arrays = unpack_arrays(row["arrays"])
    plane = None if row["plane_a"] is None else np.array([row["plane_a"], row["plane_b"], row["plane_c"]])
    return StepRecord(
        index=row["step_index"],
        cloud=arrays["cloud"],
        probabilities=arrays["probabilities"],
        observations=LabelCounts(
            arrays["observations.points"], arrays["observations.ones"], arrays["observations.total"]
        ),
        sbhm_state=state_from_arrays(unpack_arrays(row["sbhm"])),
        mu_f=arrays["mu_f"],
        sigma_f=arrays["sigma_f"],
        proposal=Proposal(row["acquisition_index"], plane, arrays["proposal.incision_indices"]),
        rng_state=parsed("rng_state"),
        decisions=tuple(OperatorDecision(**d) for d in parsed("decisions")),
        timings_s=parsed("timings"),
        driver_state=parsed("driver_state"),
        metrics=StepMetrics(row["auprc"], row["discs_left"], row["incision_accuracy"],
                            row.get("incision_accuracy_any_disc")),
        cloud_colors=arrays.get("cloud_colors"),
        planned=_planned(arrays),
        executed=_executed(arrays),
        executed_incision=arrays.get("executed.incision"),
        visible=_detail(arrays, "visible"),
        cut=_detail(arrays, "cut"),
        acquisition=row.get("acquisition") or "",
        acquisition_values=_detail(arrays, "acquisition_values"),
        em_iterations=None if (em := _detail(arrays, "em_iterations")) is None else int(em[0]),
        truth=_detail(arrays, "truth"),
        truth_visible=_detail(arrays, "truth_visible"),
        q_star_exposed=None if (seen := arrays.get("executed.q_star_exposed")) is None else bool(seen[0]),
        exposure_failures=arrays.get("exposure.failures"),
        created_s=row["created_s"],
    )
