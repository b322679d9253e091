"""Read-only attributes for the core's state owners (supervisor, estimator, controller)."""

from __future__ import annotations

from operator import attrgetter
from typing import Any

__all__ = ["read_only"]


def read_only(attribute: str, doc: str | None = None) -> Any:
    """A read-only view of ``attribute`` (dotted names allowed), for the core's state owners.

    Declared with its type as ``name: Final[T] = read_only("_name")``: mypy then types reads as
    ``T`` and refuses assignments (Final), and at run time it is a property without a setter
    (assigning raises AttributeError), as the one-line getters it replaces were. The getter is
    ``operator.attrgetter`` (C), no slower than a Python ``@property``.
    """
    return property(attrgetter(attribute), doc=doc)
