"""Per-stream state, declared once: every field's shape, dtype, fill value and range in one place.

Each stateful module of the package (the RatSLAM core's local view, pose cells, experience map and
visual odometry, the transform's topology graph) keeps the state of its ``B`` streams in one
:class:`StreamState`, described by a :class:`StateSpec` of :class:`Field` declarations. What used to be
written out per module, and differently each time, is done once here from the declaration:

* **allocation** (:meth:`StateSpec.allocate`): every field at its fill value;
* **growth** (:meth:`StreamState.grow`): the padded slot dimensions (experiences, links, templates,
  nodes ...) double (or grow to the requested count when doubling is not enough:
  :func:`grown_capacity`, the rule the agents' tables use too); every field with that dimension grows
  together;
* **save** (:meth:`StreamState.state_dict`): copies, slot dimensions trimmed to the largest count;
* **load** (:meth:`StreamState.load_state_dict`): a state is checked field by field (missing or unknown
  keys, type, dtype, shape, non-finite floats, float ranges, integer ranges, counts against their slot
  dimension, indices against their counts) *before* anything is replaced; errors name the key and what
  was expected, and a failed load changes nothing. Ids that refer to *another* container's slots are
  declared as :class:`Ref` and checked by :func:`check_refs`;
* **clear** (:meth:`StreamState.reset_streams`): the masked streams' fields back to their fill values;
* **merge** (:meth:`StreamState.append_slots`): the used slots of another state appended after this
  one's, per stream (multisession maps).

A field's shape is a tuple of dimension names and integers. ``"B"`` (the stream count) always comes
first; names listed in :attr:`StateSpec.slots` are padded slot dimensions with a count field each;
other names (e.g. ``"X"``, the pose-cell grid side) are fixed by the module when it allocates.

Modules read and write their fields as attributes: :func:`state_fields` makes every field of a spec a
property that reads and writes ``self.state[name]``.

Example:
    >>> import torch
    >>> spec = StateSpec(
    ...     "Tally",
    ...     {
    ...         "value": Field(("B", "N"), "float", doc="one number per slot"),
    ...         "count": Field(("B",), "int64", count_of="N"),
    ...     },
    ...     slots={"N": "count"},
    ... )
    >>> s = spec.allocate(num_streams=2, sizes={"N": 2})
    >>> s.grow("N", 3)  # doubles: 2 -> 4 (a need of 9 would give 9)
    >>> s.size("N")
    4
    >>> s["value"][0, :3] = torch.tensor([1.0, 2.0, 3.0]); s["count"] = torch.tensor([3, 0])
    >>> {k: tuple(v.shape) for k, v in s.state_dict().items()}  # trimmed to the largest count
    {'value': (2, 3), 'count': (2,)}
    >>> s.load_state_dict({"value": torch.zeros(2, 1), "count": torch.tensor([2, 0])})
    Traceback (most recent call last):
    ...
    ValueError: Tally.load_state_dict: 'count' = 2 exceeds the 1 stored slots of 'N'
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import torch

__all__ = [
    "BOUND_TOLERANCE",
    "Field",
    "Ref",
    "StateSpec",
    "StreamState",
    "check_refs",
    "grow_dim",
    "grow_to",
    "grown_capacity",
    "state_fields",
]

_DTYPES = {
    "int64": torch.int64,
    "bool": torch.bool,
    "float64": torch.float64,
    "float32": torch.float32,
}
#: Float bounds (:attr:`Field.low`, :attr:`Field.high`) are checked with this allowance: float images may
#: exceed [0, 1] by 1e-6 (``RatSLAM.step``'s tolerance), and means of such values round.
BOUND_TOLERANCE = 1e-5


@dataclass(frozen=True)
class Field:
    """One state field.

    Args:
        shape: dimension names and sizes, ``"B"`` first (e.g. ``("B", "N", 3)``).
        dtype: ``"float"`` (the module's float dtype), ``"float64"``, ``"int64"`` or ``"bool"``.
        fill: value of fresh and cleared entries (e.g. ``-1`` for "no experience").
        doc: what the field holds (becomes the attribute's docstring).
        minimum: integer fields: the smallest valid value in used slots (e.g. ``-1`` or ``0``).
        low, high: float fields: inclusive bounds of the values in used slots (e.g. ``low=0.0`` for
            pose-cell activity, ``0.0, 1.0`` for templates), checked up to :data:`BOUND_TOLERANCE`.
        count_of: ``(B,)`` integer fields that count the used slots of a slot dimension.
        index_of: integer fields whose values in used slots (and, for ``(B,)`` fields, everywhere) are
            ids below this count field (``-1`` allowed when ``minimum`` is ``-1``).
        saved: False for derived or per-frame fields that are rebuilt, not saved (e.g. caches).
        optional: may be absent from saved states (written before the field existed); it is then
            loaded at its fill value.
        cast: float fields: a saved float tensor of another precision is cast instead of refused.
    """

    shape: tuple[str | int, ...]
    dtype: str = "float"
    fill: float | int | bool = 0
    doc: str = ""
    minimum: int | None = None
    low: float | None = None
    high: float | None = None
    count_of: str | None = None
    index_of: str | None = None
    saved: bool = True
    optional: bool = False
    cast: bool = True

    def __post_init__(self) -> None:
        if not self.shape or self.shape[0] != "B":
            raise ValueError(f"Field: shape {self.shape!r} must start with 'B'")
        if self.dtype != "float" and self.dtype not in _DTYPES:
            raise ValueError(f"Field: dtype {self.dtype!r}: expected 'float' or one of {tuple(_DTYPES)}")
        if (self.low is not None or self.high is not None) and not self.dtype.startswith("float"):
            raise ValueError(f"Field: low / high apply to float fields, not to dtype {self.dtype!r}")
        if self.low is not None and self.high is not None and self.low > self.high:
            raise ValueError(f"Field: low={self.low} > high={self.high}")

    def bounds(self) -> str:
        """The float bounds in words (``"in [0, 1]"``, ``">= 0"``; ``""`` without any)."""
        if self.low is not None and self.high is not None:
            return f"in [{self.low:g}, {self.high:g}]"
        if self.low is not None:
            return f">= {self.low:g}"
        return f"<= {self.high:g}" if self.high is not None else ""

    def describe(self) -> str:
        """``"(B, N, 3) float: doc"``, with the bounds when there are any (``"(B, T) float >= 0: ..."``):
        the attribute docstrings and the map files' ``fields`` metadata."""
        shape = "(" + ", ".join(str(d) for d in self.shape) + (",)" if len(self.shape) == 1 else ")")
        kind = f"{self.dtype} {self.bounds()}".rstrip()
        return f"{shape} {kind}: {self.doc}"


def grown_capacity(have: int, need: int) -> int:
    """The package's one capacity rule: ``have`` when ``need`` entries fit already, else
    ``max(2 * have, need)`` (doubling, or exactly ``need`` when doubling is not enough)."""
    return have if need <= have else max(2 * have, need, 1)


def grow_to(t: torch.Tensor, dim: int, size: int, fill: float | int | bool = 0) -> torch.Tensor:
    """``t`` with dimension ``dim`` extended to ``size`` entries (new entries ``fill``, same dtype and
    device); ``t`` itself when it has that many already."""
    have = t.shape[dim]
    if size <= have:
        return t
    shape = list(t.shape)
    shape[dim] = size - have
    return torch.cat([t, t.new_full(shape, fill)], dim)


def grow_dim(t: torch.Tensor, dim: int, need: int, fill: float | int | bool = 0) -> torch.Tensor:
    """``t`` with dimension ``dim`` grown by :func:`grown_capacity` so that ``need`` entries fit (new
    entries ``fill``); ``t`` itself when it is large enough already."""
    return grow_to(t, dim, grown_capacity(t.shape[dim], need), fill)


class StateSpec:
    """The declared state of a module: ``fields`` by name and the padded ``slots`` dimensions, each
    with the name of its ``(B,)`` count field.

    Args:
        owner: the module's name, used in error messages (``"ExperienceMap"``).
        fields: name -> :class:`Field`, in save order.
        slots: padded dimension name -> count field name (e.g. ``{"N": "num_exps"}``).
    """

    def __init__(
        self, owner: str, fields: Mapping[str, Field], slots: Mapping[str, str] | None = None
    ) -> None:
        self.owner = owner
        self.fields = dict(fields)
        self.slots = dict(slots or {})
        for dim, count in self.slots.items():
            f = self.fields.get(count)
            if f is None or f.shape != ("B",) or f.count_of != dim:
                raise ValueError(
                    f"StateSpec {owner}: slot {dim!r} needs a (B,) field {count!r} with count_of={dim!r}"
                )

    def dtype_of(self, name: str, dtype: torch.dtype) -> torch.dtype:
        """The torch dtype of field ``name`` for a module of float dtype ``dtype``."""
        d = self.fields[name].dtype
        return dtype if d == "float" else _DTYPES[d]

    def _shape(self, f: Field, B: int, sizes: Mapping[str, int]) -> tuple[int, ...]:
        return tuple(B if s == "B" else (s if isinstance(s, int) else int(sizes[s])) for s in f.shape)

    def allocate(
        self,
        num_streams: int,
        sizes: Mapping[str, int] | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> StreamState:
        """A fresh :class:`StreamState`: every field at its fill value. ``sizes`` gives every dimension
        name other than ``"B"`` (slot dimensions: the initial capacity)."""
        sizes = dict(sizes or {})
        dev = torch.device(device) if device is not None else torch.device("cpu")
        tensors = {
            k: torch.full(
                self._shape(f, num_streams, sizes), f.fill, dtype=self.dtype_of(k, dtype), device=dev
            )
            for k, f in self.fields.items()
        }
        return StreamState(self, tensors, int(num_streams), dtype, dev, sizes)

    # ------------------------------------------------------------------------------------ checks
    def validate(
        self,
        state: Any,
        num_streams: int,
        sizes: Mapping[str, int],
        dtype: torch.dtype,
        where: str | None = None,
    ) -> dict[str, int]:
        """Check a saved ``state`` against the declaration; returns the sizes of its slot dimensions.

        ``sizes`` fixes the non-slot dimensions. Raises ``ValueError`` naming the first offending key.
        """
        where = where or f"{self.owner}.load_state_dict"
        if not isinstance(state, Mapping):
            raise ValueError(f"{where}: expected a dict of tensors, got {type(state).__name__}")
        saved = {k: f for k, f in self.fields.items() if f.saved}
        for k, f in saved.items():
            if k not in state and not f.optional:
                raise ValueError(f"{where}: missing key {k!r}")
        unknown = [k for k in state if k not in saved]
        if unknown:
            raise ValueError(f"{where}: unknown key {unknown[0]!r} (expected {sorted(saved)})")
        found: dict[str, int] = {}
        for k in saved:
            if k in state:
                self._check_field(where, k, state[k], num_streams, sizes, dtype, found)
        present = {k: f for k, f in saved.items() if k in state}
        for k, f in present.items():  # counts first: the index checks below rely on them
            if f.count_of is not None:
                self._check_count(where, k, f, state[k], found)
        for k, f in present.items():
            if f.count_of is None and (f.minimum is not None or f.index_of is not None):
                self._check_ids(where, k, f, state)
            if f.low is not None or f.high is not None:
                self._check_bounds(where, k, f, state)
        return found

    def _expected(self, f: Field, B: int, sizes: Mapping[str, int], found: Mapping[str, int]) -> str:
        dims = []
        for s in f.shape:
            if s == "B":
                dims.append(str(B))
            elif isinstance(s, int):
                dims.append(str(s))
            elif s in self.slots:
                dims.append(str(found[s]) if s in found else s)
            else:
                dims.append(str(int(sizes[s])))
        return "(" + ", ".join(dims) + (",)" if len(dims) == 1 else ")")

    def _check_field(self, where, k, t, B, sizes, dtype, found) -> None:
        f = self.fields[k]
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{where}: {k!r} is a {type(t).__name__}: expected a tensor")
        want = self.dtype_of(k, dtype)
        if want.is_floating_point and f.cast:
            if not t.dtype.is_floating_point:
                raise ValueError(f"{where}: {k!r} has dtype {t.dtype}: expected a floating dtype")
        elif t.dtype != want:
            raise ValueError(f"{where}: {k!r} has dtype {t.dtype}: expected {want}")
        ok = t.dim() == len(f.shape)
        for axis, s in enumerate(f.shape):
            if not ok:
                break
            if s in self.slots and s not in found:
                found[s] = t.shape[axis]
            size = (
                B if s == "B" else s if isinstance(s, int) else found[s] if s in self.slots else int(sizes[s])
            )
            ok = t.shape[axis] == size
        if not ok:
            exp = self._expected(f, B, sizes, found)
            raise ValueError(f"{where}: {k!r} has shape {tuple(t.shape)}: expected {exp}")
        if t.dtype.is_floating_point and not bool(torch.isfinite(t).all()):
            raise ValueError(f"{where}: {k!r} contains non-finite values: expected finite numbers")

    def _check_count(self, where, k, f, t, found) -> None:
        cap = found.get(f.count_of, 0)
        if bool((t < 0).any()):
            raise ValueError(f"{where}: {k!r} has negative counts: expected counts in [0, {cap}]")
        if t.numel() and int(t.max()) > cap:
            raise ValueError(
                f"{where}: {k!r} = {int(t.max())} exceeds the {cap} stored slots of {f.count_of!r}"
            )

    def used(self, name: str, state: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Mask of field ``name``'s entries in ``state`` that lie in used slots (all entries of a field
        without a slot dimension); ``state`` holds the field and its slot dimension's count."""
        return self._used(self.fields[name], state[name], state)

    def _used(self, f: Field, t: torch.Tensor, state: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Mask of ``t``'s entries that lie in used slots (all entries of fields without a slot dim)."""
        for axis, s in enumerate(f.shape):
            if s in self.slots:
                count = state[self.slots[s]]
                used = torch.arange(t.shape[axis], device=t.device)[None, :] < count[:, None].to(t.device)
                shape = [1] * t.dim()
                shape[0], shape[axis] = t.shape[0], t.shape[axis]
                return used.reshape(shape).expand_as(t)
        return torch.ones_like(t, dtype=torch.bool)

    def _check_ids(self, where, k, f, state) -> None:
        t = state[k]
        used = self._used(f, t, state)
        vals = t[used]
        if f.minimum is not None and vals.numel() and int(vals.min()) < f.minimum:
            raise ValueError(f"{where}: {k!r} has values below {f.minimum}: expected ids >= {f.minimum}")
        if f.index_of is not None:
            count = state[f.index_of]
            bound = count.reshape(count.shape + (1,) * (t.dim() - 1)).expand_as(t)[used]
            if bool((vals >= bound).any()):
                raise ValueError(
                    f"{where}: {k!r} refers to entries that do not exist: expected ids below {f.index_of!r}"
                )

    def _check_bounds(self, where, k, f, state) -> None:
        vals = state[k][self._used(f, state[k], state)].double()
        if not vals.numel():
            return
        lo, hi = float(vals.min()), float(vals.max())
        if f.low is not None and lo < f.low - BOUND_TOLERANCE:
            raise ValueError(f"{where}: {k!r} has values down to {lo:.6g}: expected values {f.bounds()}")
        if f.high is not None and hi > f.high + BOUND_TOLERANCE:
            raise ValueError(f"{where}: {k!r} has values up to {hi:.6g}: expected values {f.bounds()}")


@dataclass(frozen=True)
class Ref:
    """A relation between fields of two containers (a module's own ids are its spec's ``index_of``),
    checked by :func:`check_refs`. Names are ``"prefix.field"``, as in ``RatSLAM.state_dict``.

    Args:
        field: an integer field whose values in used slots are ids below ``count`` (negative values are
            "none", bounded by the field's ``minimum``), or, with ``same``, a ``(B,)`` count.
        count: a ``(B,)`` count field of another container.
        same: ``field`` is a count that must equal ``count`` stream by stream.

    Example:
        >>> exps = StateSpec("Exps", {"vt": Field(("B", "N"), "int64", minimum=0),
        ...                           "n": Field(("B",), "int64", count_of="N")}, slots={"N": "n"})
        >>> views = StateSpec("Views", {"count": Field(("B",), "int64")})
        >>> e, v = exps.allocate(1, {"N": 2}), views.allocate(1)
        >>> e["vt"][0, 0], e["n"][0], v["count"][0] = 3, 1, 2
        >>> check_refs({"e": e, "v": v}, [Ref("e.vt", "v.count")], "x")
        Traceback (most recent call last):
        ...
        ValueError: x: 'e.vt' refers to entries that do not exist: expected ids below 'v.count' (stream 0 ...
    """

    field: str
    count: str
    same: bool = False


def check_refs(states: Mapping[str, StreamState], refs: Any, where: str) -> None:
    """``ValueError`` naming the field when one of ``refs`` (:class:`Ref`) does not hold between the
    containers ``states`` (prefix -> :class:`StreamState`, each validated by its own spec already)."""
    for r in refs:
        prefix, name = r.field.split(".", 1)
        state = states[prefix]
        t = state[name]
        count = states[r.count.split(".", 1)[0]][r.count.split(".", 1)[1]]
        if r.same:
            bad = t != count
            if bool(bad.any()):
                b = int(bad.nonzero()[0, 0])
                raise ValueError(
                    f"{where}: {r.field!r} = {int(t[b])} in stream {b} differs from {r.count!r} = "
                    f"{int(count[b])}: expected equal counts"
                )
            continue
        bound = count.reshape(count.shape + (1,) * (t.dim() - 1)).expand_as(t)
        bad = state.spec.used(name, state) & (t >= 0) & (t >= bound)
        if bool(bad.any()):
            idx = tuple(int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"{where}: {r.field!r} refers to entries that do not exist: expected ids below {r.count!r} "
                f"(stream {idx[0]} has {int(t[idx])}, {r.count!r} is {int(count[idx[0]])})"
            )


class StreamState(Mapping):
    """The tensors of a :class:`StateSpec`, batch first: ``state[name]`` reads and assigns a field.

    Built by :meth:`StateSpec.allocate`. Assigning replaces the tensor (no copy, no check: the owning
    module's per-frame code does that); the operations below keep every field consistent.

    Example:
        >>> spec = StateSpec("Demo", {"x": Field(("B", "N")), "n": Field(("B",), "int64", count_of="N")},
        ...                  slots={"N": "n"})
        >>> s = spec.allocate(3, {"N": 4})
        >>> s.reset_streams(torch.tensor([True, False, True]))
        >>> sorted(s.keys()), s.size("N")
        (['n', 'x'], 4)
    """

    def __init__(
        self,
        spec: StateSpec,
        tensors: dict[str, torch.Tensor],
        num_streams: int,
        dtype: torch.dtype,
        device: torch.device,
        sizes: Mapping[str, int],
    ) -> None:
        self.spec = spec
        self.tensors = tensors
        self.num_streams = num_streams
        self.dtype = dtype
        self.device = device
        self.sizes = dict(sizes)
        self.initial_sizes = dict(sizes)

    # mapping protocol
    def __getitem__(self, name: str) -> torch.Tensor:
        return self.tensors[name]

    def __setitem__(self, name: str, value: torch.Tensor) -> None:
        self.tensors[name] = value

    def __iter__(self) -> Iterator[str]:
        return iter(self.tensors)

    def __len__(self) -> int:
        return len(self.tensors)

    def size(self, dim: str) -> int:
        """Current size (capacity) of dimension ``dim``."""
        for k, f in self.spec.fields.items():
            if dim in f.shape:
                return self.tensors[k].shape[f.shape.index(dim)]
        return int(self.sizes[dim])

    def count(self, dim: str) -> torch.Tensor:
        """The ``(B,)`` count field of slot dimension ``dim``."""
        return self.tensors[self.spec.slots[dim]]

    def grow(self, dim: str, need: int) -> None:
        """Grow slot dimension ``dim`` of every field that has it so that ``need`` slots fit
        (:func:`grown_capacity`)."""
        for k, f in self.spec.fields.items():
            if dim in f.shape:
                self.tensors[k] = grow_dim(self.tensors[k], f.shape.index(dim), need, f.fill)

    def reset_streams(self, mask: torch.Tensor, names: tuple[str, ...] | None = None) -> None:
        """Fields ``names`` (default all) of the streams in ``mask (B,)`` bool back to their fill values."""
        for k in names or tuple(self.spec.fields):
            f, t = self.spec.fields[k], self.tensors[k]
            m = mask.reshape((-1,) + (1,) * (t.dim() - 1))
            self.tensors[k] = torch.where(m, torch.full_like(t, f.fill), t)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Copies of the saved fields, each slot dimension trimmed to its largest count."""
        used = {dim: int(self.count(dim).max()) if self.num_streams else 0 for dim in self.spec.slots}
        out = {}
        for k, f in self.spec.fields.items():
            if not f.saved:
                continue
            t = self.tensors[k]
            for axis, s in enumerate(f.shape):
                if s in used:
                    t = t.narrow(axis, 0, used[s])
            out[k] = t.clone()
        return out

    def load_state_dict(self, state: Mapping[str, torch.Tensor], where: str | None = None) -> None:
        """Replace every field by ``state`` (from :meth:`state_dict`), checked first by
        :meth:`StateSpec.validate`; on an error nothing changes. Slot capacities become the larger of
        the saved size and the initial one; unsaved fields and absent optional ones are refilled."""
        spec = self.spec
        found = spec.validate(state, self.num_streams, self.sizes, self.dtype, where)
        sizes = {**self.sizes, **{d: max(n, int(self.initial_sizes.get(d, 1)), 1) for d, n in found.items()}}
        for dim in spec.slots:
            sizes.setdefault(dim, int(self.initial_sizes.get(dim, 1)))
        fresh = spec.allocate(self.num_streams, sizes, self.dtype, self.device).tensors
        for k, t in state.items():
            dst = fresh[k]
            region = tuple(slice(0, n) for n in t.shape)
            dst[region] = t.to(device=self.device, dtype=dst.dtype)
        self.tensors = fresh
        self.sizes = sizes

    def clone(self) -> StreamState:
        """An independent copy."""
        other = StreamState(
            self.spec, {k: v.clone() for k, v in self.tensors.items()}, self.num_streams, self.dtype,
            self.device, self.sizes,
        )  # fmt: skip
        other.initial_sizes = dict(self.initial_sizes)
        return other

    def append_slots(self, other: StreamState, dim: str) -> torch.Tensor:
        """Append, per stream, ``other``'s used slots of dimension ``dim`` after this state's used slots
        (every field with that dimension; the count grows). Returns the ``(B,)`` offsets at which
        ``other``'s slots now start, for shifting ids that refer to them. Fields without ``dim`` are
        left alone. ``other`` must have the same spec and stream count."""
        if other.spec is not self.spec or other.num_streams != self.num_streams:
            raise ValueError(f"{self.spec.owner}: append_slots needs a state of the same spec and batch size")
        count_name = self.spec.slots[dim]
        mine, theirs = self.count(dim), other.count(dim).to(self.device)
        total = mine + theirs
        self.grow(dim, int(total.max()) if self.num_streams else 0)
        m = int(theirs.max()) if self.num_streams else 0
        if m:
            pos = torch.arange(m, device=self.device)
            ok = pos[None, :] < theirs[:, None]  # (B, m)
            b, j = ok.nonzero(as_tuple=True)
            for k, f in self.spec.fields.items():
                if dim in f.shape and k != count_name:
                    axis = f.shape.index(dim)
                    src = other.tensors[k].to(self.device).movedim(axis, 1)
                    dst = self.tensors[k].movedim(axis, 1)
                    dst[b, mine[b] + j] = src[b, j].to(dst.dtype)
        self.tensors[count_name] = total
        return mine.clone()

    def take_streams(self, other: StreamState, mask: torch.Tensor) -> None:
        """Replace the streams in ``mask (B,)`` bool by ``other``'s, every field (slot dimensions grow to
        the larger of the two; padding takes the field's fill value); the other streams keep theirs.
        ``other`` must have the same spec and stream count (a multisession merge builds the merged
        state of the merging streams in ``other``).

        Example:
            >>> spec = StateSpec("Demo", {"x": Field(("B", "N")), "n": Field(("B",), "int64", count_of="N")},
            ...                  slots={"N": "n"})
            >>> a, b = spec.allocate(2, {"N": 1}), spec.allocate(2, {"N": 3})
            >>> b["x"][:] = 7.0; b["n"][:] = 3
            >>> a.take_streams(b, torch.tensor([False, True]))
            >>> a["n"].tolist(), a["x"].tolist()
            ([0, 3], [[0.0, 0.0, 0.0], [7.0, 7.0, 7.0]])
        """
        if other.spec is not self.spec or other.num_streams != self.num_streams:
            raise ValueError(f"{self.spec.owner}: take_streams needs a state of the same spec and batch size")
        m = mask.to(self.device, torch.bool).reshape(self.num_streams)
        for dim in self.spec.slots:
            self.grow(dim, other.size(dim))
        for k, f in self.spec.fields.items():
            src = other.tensors[k].to(self.device)
            for axis, d in enumerate(f.shape):
                if d in self.spec.slots:
                    src = grow_to(src, axis, self.tensors[k].shape[axis], f.fill)
            dst = self.tensors[k].clone()
            dst[m] = src[m].to(dst.dtype)
            self.tensors[k] = dst


def state_fields(spec: StateSpec):
    """Class decorator: every field of ``spec`` becomes a property reading and assigning
    ``self.state[name]`` (documented by the field's ``doc``)."""

    def install(cls):
        for name, f in spec.fields.items():
            if name in cls.__dict__:
                continue

            def getter(self, _n=name):
                return self.state.tensors[_n]

            def setter(self, value, _n=name):
                self.state.tensors[_n] = value

            setattr(cls, name, property(getter, setter, doc=f.describe().rstrip(": ")))
        return cls

    return install
