"""Map files: the whole RatSLAM state in one safetensors file with JSON metadata (never pickle).

Layout: every state tensor (``local_view.templates``, ``pose_cells.activity``, ``experience_map.*``,
...) is a safetensors entry; the header's ``__metadata__`` holds ``format = "torchrl_ratslam.map"``,
``format_version``, the package version, the config (JSON), batch size, dtype, the frame shape
(``image_shape``), the pose-cell method and the ``backend`` the map was made with.

Versions: **2** (written now) adds ``fields`` to the metadata, a JSON object that describes every state
tensor of the file (symbolic shape, dtype, bounds and meaning, from the modules' state declarations), and
``checksum`` (SHA-256 of the tensors: a damaged file is refused), and requires every declared state
field to be present. Version 2 files also carry ``backend`` (``"numba"`` or ``"torch"``) and
``metadata_checksum`` (SHA-256 of the metadata entries that rebuild the map, :data:`CHECKED_METADATA`);
files written before those two were added lack them and load as before. A map of a RatSLAM with
per-stream parameters (``RatSLAM(..., stream_params=...)``) also carries ``stream_params``, a JSON object
``{key: [one value per stream]}`` (covered by ``metadata_checksum`` when present; maps without them, and
files written before it existed, have none). **1** (read, never written)
lacks ``fields``; fields declared after it (``pose_cells.vt_delta_rad``) load at their default values.

Reading checks the whole file before anything is built (:func:`read_map_file`): the safetensors header
(length, JSON, tensor entries), every metadata entry (type and value), both checksums, and the
tensors against the metadata (stream count, pose-cell grid and template sizes of the config).
Whatever is wrong raises ``ValueError`` naming the file and the entry. Values (ranges, ids, counts,
the image shape) are checked by :meth:`~torchrl_ratslam.ratslam.RatSLAM.load_state_dict`.

Writes go to a temporary file in the same folder, are flushed to disk, then renamed over the target,
so a crash or a bad state never leaves a partial or half-updated map behind.

Example:
    >>> import tempfile, torch
    >>> from torchrl_ratslam.ratslam import RatSLAM
    >>> slam = RatSLAM("irat")
    >>> _ = slam.step(torch.zeros(120, 160, dtype=torch.uint8), vtrans=0.1, vrot=0.0, dt=0.1)
    >>> path = tempfile.mkdtemp() + "/map.safetensors"
    >>> _ = slam.save(path)
    >>> int(RatSLAM.load(path).num_exps)
    1
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from torchrl_ratslam import __version__
from torchrl_ratslam.ratslam.config import RatSLAMConfig, check_stream_params

__all__ = [
    "CHECKED_METADATA",
    "FORMAT",
    "FORMAT_VERSION",
    "READABLE_VERSIONS",
    "atomic_save_tensors",
    "fsync_dir",
    "metadata_checksum",
    "read_map_file",
    "read_metadata",
    "save_ratslam",
    "tensors_checksum",
]

FORMAT = "torchrl_ratslam.map"
FORMAT_VERSION = 2
#: Versions this package reads.
READABLE_VERSIONS = (1, 2)
#: The metadata entries that rebuild the map, covered by ``metadata_checksum`` (the others are the
#: format's own: ``format``, ``format_version``, ``package_version``, ``fields``, ``checksum``), and
#: ``stream_params``, covered too where a file has it (so that older files keep their checksums).
CHECKED_METADATA = ("backend", "batch_size", "config", "dtype", "extra", "image_shape", "pose_cell_method")
_OPTIONAL_CHECKED = ("stream_params",)
_DTYPES = {"float32": torch.float32, "float64": torch.float64}
_BACKENDS = ("numba", "torch")
_POSE_CELL_METHODS = ("auto", "full")
_HEADER_MAX = 100_000_000  # bytes: safetensors' own limit


def _umask_mode() -> int:
    """The mode a new file gets from the user's umask (``mkstemp`` alone would give 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _remove_stale_temporaries(path: Path) -> None:
    """Delete temporary files an interrupted save of ``path`` left behind (``.<name>.*.tmp``)."""
    for old in path.parent.glob(f".{path.name}.*.tmp"):
        try:
            old.unlink()
        except OSError:
            pass


def atomic_save_tensors(tensors: dict[str, torch.Tensor], path: str | Path, metadata: dict[str, str]) -> Path:
    """Write ``tensors`` + ``metadata`` to ``path`` via a temporary file in the same folder, flushed to
    disk, renamed over the target, then the folder flushed: a crash leaves the old or the new file, never
    a partial one, and the temporaries of earlier interrupted saves are removed first. The file gets the
    mode the umask gives new files."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"path: {str(path)!r} is a directory, expected a file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        try:
            save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, tmp, metadata=metadata)
        except SafetensorError as e:  # a full disk reaches us as "... (os error 28)"
            if "os error 28" not in str(e):
                raise
            raise OSError(errno.ENOSPC, "No space left on device") from e
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.errno == errno.ENOSPC:
            kept = "the old file is kept" if path.exists() else "nothing was written"
            msg = f"no space left on the device while writing {str(path)!r}; {kept}"
            raise OSError(errno.ENOSPC, msg) from e
        raise
    fsync_dir(path.parent)
    return path


def fsync_dir(folder: Path) -> None:
    """Flush a folder's entries (a rename into it) to disk, where the OS allows it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def tensors_checksum(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes, in name order (the map files' ``checksum``
    metadata: a flipped data bit becomes a clear error instead of a silently different map)."""
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().contiguous().cpu()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def metadata_checksum(meta: dict[str, str]) -> str:
    """SHA-256 over the :data:`CHECKED_METADATA` entries of ``meta`` (a missing entry counts as absent):
    the map files' ``metadata_checksum``, which makes a damaged config or batch size a clear error."""
    covered = {k: meta.get(k) for k in CHECKED_METADATA}
    covered.update({k: meta[k] for k in _OPTIONAL_CHECKED if k in meta})
    return hashlib.sha256(json.dumps(covered, sort_keys=True).encode()).hexdigest()


def save_ratslam(
    slam: Any,
    path: str | Path,
    extra_metadata: dict[str, Any] | None = None,
    extra_tensors: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Save a :class:`~torchrl_ratslam.ratslam.RatSLAM` to ``path`` (see the module docstring).

    ``extra_tensors`` (names must start with ``extra.``) and ``extra_metadata`` (JSON-serialisable) travel
    in the same file, e.g. a transform's topology graph; read them back with ``RatSLAM.load_with_extra``."""
    extra_tensors = dict(extra_tensors or {})
    bad = [k for k in extra_tensors if not k.startswith("extra.")]
    if bad:
        raise ValueError(f"extra_tensors: names must start with 'extra.', got {bad[0]!r}")
    meta = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "package_version": __version__,
        "config": json.dumps(slam.config.to_dict(), sort_keys=True),
        "batch_size": json.dumps(list(slam.batch_size)),
        "dtype": "float64" if slam.dtype == torch.float64 else "float32",
        "pose_cell_method": slam.pose_cell_method,
        "backend": slam.backend,
        "image_shape": json.dumps(list(slam.image_shape) if slam.image_shape is not None else None),
        "extra": json.dumps(extra_metadata or {}, sort_keys=True),
        "fields": json.dumps(slam.state_fields(), sort_keys=True),
    }
    stream_params = getattr(slam, "stream_params", None)
    if stream_params:  # float64 values as JSON numbers: repr round-trips them exactly
        meta["stream_params"] = json.dumps(
            {k: [float(x) for x in v.reshape(-1).tolist()] for k, v in stream_params.items()}, sort_keys=True
        )
    tensors = {**slam.state_dict(), **extra_tensors}
    meta["checksum"] = tensors_checksum(tensors)
    meta["metadata_checksum"] = metadata_checksum(meta)
    return atomic_save_tensors(tensors, path, meta)


def _where(path: str | Path) -> str:
    return f"map file {str(path)!r}"


def _read_header(path: Path) -> dict[str, Any]:
    """The safetensors header of ``path`` as a dict, its structure checked: the 8-byte length, UTF-8
    JSON object, every tensor entry (``dtype``, ``shape``, ``data_offsets`` inside the file) and the
    metadata (a JSON object of strings)."""
    where = _where(path)
    if not path.is_file():
        raise ValueError(f"{where} does not exist")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise ValueError(f"{where} is truncated ({size} bytes): not a safetensors file")
        n = int.from_bytes(head, "little")
        if n <= 0 or n > _HEADER_MAX or 8 + n > size:
            raise ValueError(f"{where} is truncated or not a safetensors file (header size {n})")
        raw = f.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"{where} has a corrupt header: {e}") from None
    if not isinstance(header, dict):
        raise ValueError(f"{where} has a corrupt header: a JSON {type(header).__name__}, expected an object")
    meta = header.get("__metadata__")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(
            f"{where} is not a torchrl_ratslam map (metadata 'format' is "
            f"{None if not isinstance(meta, dict) else meta.get('format')!r}, expected {FORMAT!r})"
        )
    for k, v in meta.items():
        if not isinstance(v, str):
            raise ValueError(f"{where}: metadata {k!r} is a {type(v).__name__}: expected a string")
    end = 0
    for k, v in header.items():
        if k != "__metadata__":
            end = max(end, _entry_end(where, k, v))
    if 8 + n + end > size:
        raise ValueError(f"{where} is truncated: tensor data ends past the end of the file")
    return header


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _entry_end(where: str, name: str, entry: Any) -> int:
    """End offset of one tensor entry of the header, after checking its fields' types."""
    if not isinstance(entry, dict):
        raise ValueError(f"{where} has a corrupt header: tensor {name!r} is a {type(entry).__name__}")
    shape, offsets = entry.get("shape"), entry.get("data_offsets")
    if not isinstance(entry.get("dtype"), str):
        raise ValueError(f"{where} has a corrupt header: tensor {name!r} has no dtype string")
    if not isinstance(shape, list) or not all(_is_int(d) and d >= 0 for d in shape):
        raise ValueError(f"{where} has a corrupt header: tensor {name!r} has shape {shape!r}")
    if (
        not isinstance(offsets, list)
        or len(offsets) != 2
        or not all(_is_int(o) for o in offsets)
        or not 0 <= offsets[0] <= offsets[1]
    ):
        raise ValueError(f"{where} has a corrupt header: tensor {name!r} has data_offsets {offsets!r}")
    return offsets[1]


def read_metadata(path: str | Path) -> dict[str, str]:
    """The JSON metadata of a map file, after checking that it is one of ours and not too new (and the
    header's structure: see :func:`read_map_file`)."""
    path = Path(path)
    where = _where(path)
    meta = _read_header(path)["__metadata__"]
    try:
        version = int(meta.get("format_version", "-1"))
    except ValueError:
        raise ValueError(
            f"{where}: format_version {meta.get('format_version')!r} is not an integer"
        ) from None
    if version > FORMAT_VERSION:
        raise ValueError(
            f"{where} has format_version {version}, newer than this package supports "
            f"({FORMAT_VERSION}); upgrade torchrl-ratslam"
        )
    if version not in READABLE_VERSIONS:
        raise ValueError(f"{where} has an invalid format_version {version}")
    return meta


def load_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """All tensors of a map file (CPU), with safetensors errors turned into ``ValueError``."""
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, RuntimeError, ValueError, TypeError) as e:
        raise ValueError(f"{_where(path)} is corrupt: {e}") from None


def _json(where: str, meta: dict[str, str], key: str, default: str | None = None) -> Any:
    """Metadata entry ``key`` decoded from JSON (``default`` when absent; absent without one: error)."""
    text = meta.get(key, default)
    if text is None:
        raise ValueError(f"{where} has incomplete metadata: missing {key!r}")
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        raise ValueError(f"{where}: metadata {key!r} = {text[:80]!r} is not valid JSON") from None


def _choice(where: str, meta: dict[str, str], key: str, choices: tuple[str, ...], default: Any) -> Any:
    value = meta.get(key, default)
    if value is not default and value not in choices:
        raise ValueError(f"{where}: metadata {key!r} = {value!r}: expected one of {choices}")
    return value


def _sizes(where: str, key: str, value: Any, lengths: range | None, what: str) -> tuple[int, ...]:
    """A JSON list of positive integers (of a length in ``lengths``, when given), as a tuple."""
    ok = isinstance(value, list) and all(_is_int(v) and v > 0 for v in value)
    ok = ok and (lengths is None or len(value) in lengths)
    if not ok:
        raise ValueError(f"{where}: metadata {key!r} = {value!r}: expected {what}")
    return tuple(value)


def _decode(where: str, meta: dict[str, str]) -> dict[str, Any]:
    """The typed metadata entries (see :func:`read_map_file`), each checked; errors name the key."""
    config = _json(where, meta, "config")
    if not isinstance(config, dict):
        raise ValueError(f"{where}: metadata 'config' is a JSON {type(config).__name__}: expected an object")
    try:
        config = RatSLAMConfig.from_dict(config)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: metadata 'config': {e}") from None
    image_shape = _json(where, meta, "image_shape")
    if image_shape is not None:
        image_shape = _sizes(where, "image_shape", image_shape, range(2, 4), "null, [H, W] or [H, W, 3]")
        if len(image_shape) == 3 and image_shape[2] != 3:
            raise ValueError(f"{where}: metadata 'image_shape' = {list(image_shape)}: expected [H, W, 3]")
    dtype = _choice(where, meta, "dtype", tuple(_DTYPES), None)
    if dtype is None:
        raise ValueError(f"{where} has incomplete metadata: missing 'dtype'")
    extra = _json(where, meta, "extra", "{}")
    if not isinstance(extra, dict):
        raise ValueError(f"{where}: metadata 'extra' is a JSON {type(extra).__name__}: expected an object")
    version = int(meta["format_version"])
    if version >= 2 and "fields" not in meta:
        raise ValueError(f"{where}: format_version {version} needs the 'fields' metadata")
    fields = _json(where, meta, "fields") if "fields" in meta else None
    if "fields" in meta and (
        not isinstance(fields, dict) or not all(isinstance(v, str) for v in fields.values())
    ):
        raise ValueError(f"{where}: metadata 'fields' is not a JSON object of descriptions")
    batch_size = _sizes(
        where, "batch_size", _json(where, meta, "batch_size"), None, "a list of positive integers"
    )
    stream_params = None
    if "stream_params" in meta:
        sp = _json(where, meta, "stream_params")
        if not isinstance(sp, dict) or not all(
            isinstance(v, list) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
            for v in sp.values()
        ):
            raise ValueError(f"{where}: metadata 'stream_params' is not a JSON object of number lists")
        try:
            stream_params = check_stream_params(config, sp, int(math.prod(batch_size)), "RatSLAM")
        except ValueError as e:
            raise ValueError(f"{where}: metadata 'stream_params': {e}") from None
    return {
        "config": config,
        "batch_size": batch_size,
        "stream_params": stream_params or None,
        "dtype": _DTYPES[dtype],
        "image_shape": image_shape,
        "pose_cell_method": _choice(where, meta, "pose_cell_method", _POSE_CELL_METHODS, "auto"),
        "backend": _choice(where, meta, "backend", _BACKENDS, None),
        "extra": extra,
        "format_version": version,
        "fields": fields,
    }


def _check_against_metadata(where: str, tensors: dict[str, torch.Tensor], f: dict[str, Any]) -> None:
    """The tensors agree with the metadata: every state tensor has the batch's stream count first, the
    pose-cell grid and the templates have the config's sizes (checked before anything is allocated)."""
    B = int(math.prod(f["batch_size"]))
    for k, t in tensors.items():
        if not k.startswith("extra.") and (t.dim() == 0 or t.shape[0] != B):
            raise ValueError(
                f"{where}: {k!r} has shape {tuple(t.shape)}, but metadata 'batch_size' = "
                f"{list(f['batch_size'])} gives {B} streams"
            )
    c = f["config"]
    expect = {
        "pose_cells.activity": ((c.pc_dim_xy, c.pc_dim_xy, c.pc_dim_th), "pc_dim_xy, pc_dim_xy, pc_dim_th"),
        "local_view.templates": ((c.template_y_size, c.template_x_size), "template_y_size, template_x_size"),
    }
    for k, (sizes, names) in expect.items():
        t = tensors.get(k)
        if t is not None and tuple(t.shape[-len(sizes) :]) != sizes:
            raise ValueError(
                f"{where}: {k!r} has shape {tuple(t.shape)}, but the metadata 'config' gives ({names}) "
                f"= {sizes}"
            )


def read_map_file(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``(tensors, fields)`` of a map file written by :func:`save_ratslam`, all validated: the CPU tensors
    and the decoded metadata ``config`` (a :class:`RatSLAMConfig`), ``batch_size``, ``stream_params``
    (``{key: (B,) float64 array}``, or ``None`` in maps without per-stream parameters), ``dtype``,
    ``image_shape``, ``pose_cell_method``, ``backend`` (``None`` in files written before it was recorded)
    and ``extra`` (the extra metadata). The file format only:
    :meth:`RatSLAM.load <torchrl_ratslam.ratslam.RatSLAM.load>` builds the map from them.

    Checked in this order, each failure a ``ValueError`` naming the file and what was wrong: the header
    (:func:`read_metadata`), ``metadata_checksum`` (when present), every metadata entry's type and value,
    the tensors (safetensors), ``checksum`` and ``fields`` (version 2), the tensors' shapes against the
    metadata (stream count, pose-cell grid, template size)."""
    where = _where(path)
    meta = read_metadata(path)
    if "metadata_checksum" in meta and meta["metadata_checksum"] != metadata_checksum(meta):
        raise ValueError(
            f"{where} is damaged: its metadata ({', '.join(CHECKED_METADATA)}) do not match the "
            "metadata_checksum saved with it"
        )
    fields = _decode(where, meta)
    tensors = load_tensors(path)
    if fields["format_version"] >= 2:
        if meta.get("checksum") != tensors_checksum(tensors):
            raise ValueError(f"{where} is damaged: its data do not match the checksum saved with it")
        described = fields["fields"]
        state = {k for k in tensors if not k.startswith("extra.")}
        if set(described) != state:
            odd = sorted(set(described) ^ state)[0]
            raise ValueError(f"{where}: its 'fields' metadata and its tensors disagree on {odd!r}")
    _check_against_metadata(where, tensors, fields)
    return tensors, fields
