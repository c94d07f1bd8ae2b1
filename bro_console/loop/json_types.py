"""JSON values as the loop stores and shows them (session rows, driver state, the generator state): a
recursive alias, so that what is genuinely free-form JSON is typed as JSON rather than ``Any``."""

from __future__ import annotations

from typing import TypeAlias, Union

Json: TypeAlias = Union["dict[str, Json]", "list[Json]", str, int, float, bool, None]
"""Any JSON value (what ``json.loads`` returns)."""

JsonObject: TypeAlias = "dict[str, Json]"
"""A JSON object."""
