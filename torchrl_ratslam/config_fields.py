"""The one declaration style for configuration dataclasses: documented, range-checked fields.

:class:`~torchrl_ratslam.ratslam.RatSLAMConfig`, the maze env's ``MazeConfig`` and the agent and policy
configs (hydra groups ``agent`` / ``policy``) all declare their fields with :func:`config_field` (a
number, bool or string with its meaning and its range) or :func:`choice_field` (one of a few strings),
and check them with :func:`check_fields` at construction. The type comes from the annotation; ``X | None``
also accepts ``None``. Errors read ``"<Owner>.<name> = <value>: expected <what> (<meaning>)"``.

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class Demo:
    ...     rate: float = config_field(0.5, "learning rate", lo=0.0, lo_open=True, hi=1.0)
    ...     mode: str = choice_field("fast", "how to run", ("fast", "exact"))
    ...     def __post_init__(self):
    ...         check_fields(self, "Demo")
    >>> Demo(rate=0.1).rate
    0.1
    >>> Demo(rate=0.0)
    Traceback (most recent call last):
    ...
    ValueError: Demo.rate = 0.0: expected a number > 0.0 and <= 1.0 (learning rate)
"""

from __future__ import annotations

import math
import numbers
from dataclasses import field, fields
from typing import Any

__all__ = ["check_field", "check_fields", "choice_field", "config_field"]

_MISSING = object()


def config_field(
    default: Any = _MISSING,
    doc: str = "",
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    default_factory: Any = None,
):
    """A documented dataclass field, checked by :func:`check_fields`: ``lo`` / ``hi`` bounds (open with
    ``lo_open`` / ``hi_open``) for numbers; bools and strings are type-checked; other annotated types
    (tuples, nested configs) are left to the owner's own checks."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open}
    if default_factory is not None:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


def choice_field(default: str, doc: str, choices: tuple[str, ...]):
    """A documented string field restricted to ``choices``."""
    return field(default=default, metadata={"doc": doc, "choices": tuple(choices)})


def _range_text(kind: str, m: dict) -> str:
    parts = []
    if m.get("lo") is not None:
        parts.append(f"{'>' if m['lo_open'] else '>='} {m['lo']}")
    if m.get("hi") is not None:
        parts.append(f"{'<' if m['hi_open'] else '<='} {m['hi']}")
    return f"{kind} " + " and ".join(parts) if parts else kind


def check_field(owner: str, name: str, annotation: Any, meta: Any, value: Any, coerce: bool = True) -> Any:
    """The checked value of field ``name`` of ``owner``: numpy integers become ``int`` (and, with
    ``coerce``, integral floats of integer fields too); raises ``ValueError`` naming the field."""
    kind, _, rest = str(annotation).partition("|")
    kind, optional = kind.strip(), "None" in rest
    where, doc = f"{owner}.{name} = {value!r}", meta.get("doc", "")
    if "choices" in meta:
        if value not in meta["choices"]:
            raise ValueError(f"{where}: expected one of {list(meta['choices'])} ({doc})")
        return value
    if value is None:
        if optional or kind not in ("int", "float", "bool", "str"):
            return None
        raise ValueError(f"{where}: expected a value, not null ({doc})")
    if kind == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected a bool ({doc})")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string ({doc})")
        return value
    if kind not in ("int", "float"):
        return value  # tuples, nested configs: the owner checks them
    if coerce and kind == "int" and isinstance(value, float) and value.is_integer():
        value = int(value)
    numeric = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not numeric or (kind == "int" and not isinstance(value, numbers.Integral)):
        raise ValueError(f"{where}: expected {'an integer' if kind == 'int' else 'a number'} ({doc})")
    if kind == "int":
        value = int(value)
    if not math.isfinite(value):
        raise ValueError(f"{where}: expected a finite number ({doc})")
    lo, hi = meta.get("lo"), meta.get("hi")
    below = lo is not None and (value < lo or (meta.get("lo_open") and value == lo))
    above = hi is not None and (value > hi or (meta.get("hi_open") and value == hi))
    if below or above:
        text = ("null or " if optional else "") + ("an integer" if kind == "int" else "a number")
        raise ValueError(f"{where}: expected {_range_text(text, meta)} ({doc})")
    return value


def check_fields(cfg: Any, owner: str, coerce: bool = True) -> None:
    """Check (and normalise, see :func:`check_field`) every declared field of the dataclass ``cfg``;
    frozen dataclasses are supported."""
    for f in fields(cfg):
        if "doc" not in f.metadata and "choices" not in f.metadata:
            continue
        value = getattr(cfg, f.name)
        checked = check_field(owner, f.name, f.type, f.metadata, value, coerce)
        if checked is not value:
            object.__setattr__(cfg, f.name, checked)
