"""Map files: the whole RatSLAM state in one safetensors file with JSON metadata (never pickle).

Layout: every state tensor (``local_view.templates``, ``pose_cells.activity``, ``experience_map.*``,
...) is a safetensors entry; the header's ``__metadata__`` holds ``format = "torchrl_ratslam.map"``,
``format_version``, the package version, the config (JSON), batch size, dtype and the frame shape.

Versions: **2** (written now) adds ``fields`` to the metadata, a JSON object that describes every state
tensor of the file (symbolic shape, dtype and meaning, from the modules' state declarations), and
``checksum`` (SHA-256 of the tensors: a damaged file is refused), and requires every declared state
field to be present. **1** (read, never written) lacks ``fields``; fields
declared after it (``pose_cells.vt_delta_rad``) load at their default values.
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

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from torchrl_ratslam import __version__
from torchrl_ratslam.ratslam.config import RatSLAMConfig

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "READABLE_VERSIONS",
    "atomic_save_tensors",
    "fsync_dir",
    "read_map_file",
    "read_metadata",
    "save_ratslam",
]

FORMAT = "torchrl_ratslam.map"
FORMAT_VERSION = 2
#: Versions this package reads.
READABLE_VERSIONS = (1, 2)
_DTYPES = {"float32": torch.float32, "float64": torch.float64}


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
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, tmp, metadata=metadata)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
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
        "image_shape": json.dumps(list(slam.image_shape) if slam.image_shape is not None else None),
        "extra": json.dumps(extra_metadata or {}, sort_keys=True),
        "fields": json.dumps(slam.state_fields(), sort_keys=True),
    }
    tensors = {**slam.state_dict(), **extra_tensors}
    meta["checksum"] = tensors_checksum(tensors)
    return atomic_save_tensors(tensors, path, meta)


def read_metadata(path: str | Path) -> dict[str, str]:
    """The JSON metadata of a map file, after checking that it is one of ours and not too new."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"map file {str(path)!r} does not exist")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise ValueError(f"map file {str(path)!r} is truncated ({size} bytes): not a safetensors file")
        n = int.from_bytes(head, "little")
        if n <= 0 or n > 100_000_000 or 8 + n > size:
            raise ValueError(
                f"map file {str(path)!r} is truncated or not a safetensors file (header size {n})"
            )
        try:
            header = json.loads(f.read(n))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"map file {str(path)!r} has a corrupt header: {e}") from None
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(
            f"map file {str(path)!r} is not a torchrl_ratslam map (metadata 'format' is "
            f"{None if not isinstance(meta, dict) else meta.get('format')!r}, expected {FORMAT!r})"
        )
    try:
        version = int(meta.get("format_version", "-1"))
    except ValueError:
        raise ValueError(
            f"map file {str(path)!r}: format_version {meta.get('format_version')!r} is not an integer"
        ) from None
    if version > FORMAT_VERSION:
        raise ValueError(
            f"map file {str(path)!r} has format_version {version}, newer than this package supports "
            f"({FORMAT_VERSION}); upgrade torchrl-ratslam"
        )
    if version not in READABLE_VERSIONS:
        raise ValueError(f"map file {str(path)!r} has an invalid format_version {version}")
    ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__" and isinstance(v, dict)]
    if ends and 8 + n + max(ends) > size:
        raise ValueError(f"map file {str(path)!r} is truncated: tensor data ends past the end of the file")
    return meta


def load_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """All tensors of a map file (CPU), with safetensors errors turned into ``ValueError``."""
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, RuntimeError, ValueError) as e:
        raise ValueError(f"map file {str(path)!r} is corrupt: {e}") from None


def read_map_file(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``(tensors, fields)`` of a map file written by :func:`save_ratslam`, all validated: the CPU tensors
    and the decoded metadata ``config`` (a :class:`RatSLAMConfig`), ``batch_size``, ``dtype``,
    ``image_shape``, ``pose_cell_method`` and ``extra`` (the extra metadata). The file format only:
    :meth:`RatSLAM.load <torchrl_ratslam.ratslam.RatSLAM.load>` builds the map from them."""
    meta = read_metadata(path)
    try:
        image_shape = json.loads(meta["image_shape"])
        fields = {
            "config": RatSLAMConfig.from_dict(json.loads(meta["config"])),
            "batch_size": tuple(json.loads(meta["batch_size"])),
            "dtype": _DTYPES[meta["dtype"]],
            "image_shape": tuple(image_shape) if image_shape is not None else None,
            "pose_cell_method": meta.get("pose_cell_method", "auto"),
            "extra": json.loads(meta.get("extra", "{}")),
            "format_version": int(meta["format_version"]),
            "fields": json.loads(meta["fields"]) if "fields" in meta else None,
        }
    except (KeyError, json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"map file {str(path)!r} has incomplete metadata: {e!r}") from None
    tensors = load_tensors(path)
    if fields["format_version"] >= 2:
        if meta.get("checksum") != tensors_checksum(tensors):
            raise ValueError(
                f"map file {str(path)!r} is damaged: its data do not match the checksum saved with it"
            )
        described = fields["fields"]
        if not isinstance(described, dict):
            raise ValueError(f"map file {str(path)!r}: format_version 2 needs the 'fields' metadata")
        state = {k for k in tensors if not k.startswith("extra.")}
        if set(described) != state:
            odd = sorted(set(described) ^ state)[0]
            raise ValueError(
                f"map file {str(path)!r}: its 'fields' metadata and its tensors disagree on {odd!r}"
            )
    return tensors, fields
