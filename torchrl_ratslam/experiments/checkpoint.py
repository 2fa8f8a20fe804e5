"""Training checkpoints as safetensors + JSON: one consistent snapshot of a run, written as one unit.

A checkpoint of a run directory is

* ``checkpoints/<n>/state.safetensors``: every tensor of the snapshot (agent, replay memory, policy and
  sampler random streams, trial tables, the env's positions and random generator, the collector's
  pending observation), with the nesting of the Python state stored as JSON in the file's metadata;
* ``checkpoints/<n>/map.safetensors``: the RatSLAM map and topology graph (the map-file format of
  :mod:`torchrl_ratslam.ratslam.io`), when the env has a
  :class:`~torchrl_ratslam.transforms.RatSLAMTransform`;
* ``checkpoint.json``: the commit record. It names the snapshot folder and holds the SHA-256 of each of
  its files, the trials completed and the run's configuration.

A save writes a new snapshot folder under a temporary name, flushes every file to disk, renames the
folder into place, and only then replaces ``checkpoint.json`` (written to a temporary file, flushed,
renamed, folder flushed). Killed at any moment, a run directory therefore holds the old or the new
checkpoint, whole. Folders of older or interrupted saves are removed by the next save. Nothing is
unpickled: the JSON tree holds numbers, strings, lists and markers for tensors, tuples, numpy arrays,
sizes and devices only, and anything else is refused when saving.

Example:
    >>> import tempfile, torch
    >>> from torchrl_ratslam.experiments.checkpoint import read_checkpoint, write_checkpoint
    >>> run = tempfile.mkdtemp()
    >>> _ = write_checkpoint(run, {"agent": {"w": torch.ones(2)}, "step": 3, "shape": (2, 1)})
    >>> state, files = read_checkpoint(run)
    >>> state["agent"]["w"].tolist(), state["step"], state["shape"]
    ([1.0, 1.0], 3, (2, 1))
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import tempfile
from collections import OrderedDict
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open

from torchrl_ratslam import __version__
from torchrl_ratslam.ratslam.io import atomic_save_tensors, fsync_dir

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "POINTER_NAME",
    "SNAPSHOT_DIR",
    "atomic_write_text",
    "CheckpointError",
    "decode_tree",
    "encode_tree",
    "has_checkpoint",
    "read_checkpoint",
    "read_json",
    "read_pointer",
    "write_checkpoint",
]

CHECKPOINT_FORMAT = "torchrl_ratslam.checkpoint"
CHECKPOINT_VERSION = 1
POINTER_NAME = "checkpoint.json"
SNAPSHOT_DIR = "checkpoints"
STATE_FILE = "state.safetensors"
LEGACY_NAME = "checkpoint.pt"
_TMP_PREFIX = ".tmp-"


class CheckpointError(ValueError):
    """A checkpoint that cannot be read (missing, damaged, foreign) or a state that cannot be saved."""


# ------------------------------------------------------------------------------------- the JSON tree
def encode_tree(obj: Any, tensors: dict[str, torch.Tensor] | None = None, path: str = "") -> Any:
    """A JSON-able tree of ``obj``; its tensors (and numpy arrays) go to ``tensors`` under their dotted
    path. Dicts, lists, tuples, ``torch.Size``, devices, dtypes, numbers, strings, ``None`` and torch
    generators (as their state) are kept; anything else raises :class:`CheckpointError` naming its path."""
    if tensors is None:
        raise TypeError("encode_tree: pass the dict that receives the tensors")
    where = path or "<root>"
    if isinstance(obj, torch.Tensor):
        tensors[path] = obj.detach().cpu().clone().contiguous()
        return {"__tensor__": path, "device": str(obj.device)}
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            raise CheckpointError(f"checkpoint state {where!r}: numpy object arrays cannot be saved")
        tensors[path] = torch.from_numpy(np.ascontiguousarray(obj).copy())
        return {"__ndarray__": path}
    if isinstance(obj, torch.Generator):
        tensors[path] = obj.get_state().clone()
        return {"__generator__": path, "device": str(obj.device)}
    if isinstance(obj, (bool, int, float, str)) or obj is None:
        if isinstance(obj, float) and not np.isfinite(obj):
            return {"__float__": repr(obj)}
        return obj
    if isinstance(obj, np.generic):
        return encode_tree(obj.item(), tensors, path)
    if isinstance(obj, torch.Size):
        return {"__size__": list(obj)}
    if isinstance(obj, torch.device):
        return {"__device__": str(obj)}
    if isinstance(obj, torch.dtype):
        return {"__dtype__": str(obj).removeprefix("torch.")}
    if isinstance(obj, Mapping):
        keys = list(obj)
        if all(isinstance(k, str) and k and "." not in k and not k.startswith("__") for k in keys):
            enc: Any = {k: encode_tree(obj[k], tensors, f"{path}.{k}" if path else k) for k in keys}
        else:
            enc = {
                "__items__": [
                    [encode_tree(k, tensors, f"{path}.k{i}"), encode_tree(obj[k], tensors, f"{path}.{i}")]
                    for i, k in enumerate(keys)
                ]
            }
        meta = getattr(obj, "_metadata", None)  # state dicts of modules and TensorDicts carry one
        if meta is None:
            return enc
        return {"__mapping__": enc, "__metadata__": encode_tree(dict(meta), tensors, f"{path}.__metadata__")}
    if isinstance(obj, (list, tuple)):
        out = [encode_tree(v, tensors, f"{path}.{i}" if path else str(i)) for i, v in enumerate(obj)]
        return out if isinstance(obj, list) else {"__tuple__": out}
    raise CheckpointError(
        f"checkpoint state {where!r}: cannot save a {type(obj).__name__} (tensors, arrays, numbers, strings "
        "and containers of them only)"
    )


def decode_tree(tree: Any, tensors: Mapping[str, torch.Tensor], where: str = "checkpoint") -> Any:
    """The inverse of :func:`encode_tree`; a marker naming a missing tensor raises
    :class:`CheckpointError`."""

    def tensor(key: Any) -> torch.Tensor:
        if not isinstance(key, str) or key not in tensors:
            raise CheckpointError(f"{where}: the state refers to a tensor {key!r} that the file lacks")
        return tensors[key]

    if isinstance(tree, list):
        return [decode_tree(v, tensors, where) for v in tree]
    if not isinstance(tree, dict):
        if isinstance(tree, (bool, int, float, str)) or tree is None:
            return tree
        raise CheckpointError(f"{where}: unexpected {type(tree).__name__} in the state tree")
    try:
        if "__tensor__" in tree:
            return tensor(tree["__tensor__"]).to(tree.get("device", "cpu"))
        if "__ndarray__" in tree:
            return tensor(tree["__ndarray__"]).numpy().copy()
        if "__generator__" in tree:
            g = torch.Generator(device=tree.get("device", "cpu"))
            g.set_state(tensor(tree["__generator__"]))
            return g
        if "__float__" in tree:
            return float(tree["__float__"])
        if "__size__" in tree:
            return torch.Size(tree["__size__"])
        if "__device__" in tree:
            return torch.device(tree["__device__"])
        if "__dtype__" in tree:
            return getattr(torch, str(tree["__dtype__"]))
        if "__tuple__" in tree:
            return tuple(decode_tree(v, tensors, where) for v in tree["__tuple__"])
        if "__items__" in tree:
            return OrderedDict(
                (decode_tree(k, tensors, where), decode_tree(v, tensors, where)) for k, v in tree["__items__"]
            )
        if "__mapping__" in tree:
            out = decode_tree(tree["__mapping__"], tensors, where)
            out._metadata = OrderedDict(decode_tree(tree["__metadata__"], tensors, where))
            return out
    except CheckpointError:
        raise
    except (TypeError, ValueError, RuntimeError, AttributeError) as e:
        raise CheckpointError(
            f"{where}: a damaged entry in the state tree ({type(e).__name__}: {e})"
        ) from None
    return OrderedDict((k, decode_tree(v, tensors, where)) for k, v in tree.items())


# ------------------------------------------------------------------------------------- writing
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a flushed temporary file renamed over it (then the folder is
    flushed): readers see the old or the new text, whole."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def _no_space(e: OSError, run: Path, what: str) -> OSError:
    if e.errno == errno.ENOSPC:
        kept = (
            "the previous checkpoint is kept"
            if (run / POINTER_NAME).exists()
            else "no checkpoint was written"
        )
        return OSError(
            errno.ENOSPC, f"no space left on the device while writing {what} in {str(run)!r}; {kept}"
        )
    return e


def _clean_snapshots(run: Path, keep: str | None) -> None:
    """Remove snapshot folders other than ``keep`` (older saves, interrupted ones) and stale temporaries."""
    snaps = run / SNAPSHOT_DIR
    if snaps.is_dir():
        for p in snaps.iterdir():
            if p.name != keep:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    for p in run.glob(f".{POINTER_NAME}.*.tmp"):
        p.unlink(missing_ok=True)


def write_checkpoint(
    run_dir: str | os.PathLike,
    state: Mapping[str, Any],
    files: Mapping[str, Callable[[Path], Any]] | None = None,
    info: Mapping[str, Any] | None = None,
) -> Path:
    """Save ``state`` (see :func:`encode_tree`) and the extra ``files`` (name -> writer called with the
    target path, e.g. ``{"map.safetensors": transform.save}``) as the run's checkpoint, atomically (see
    the module docstring); ``info`` (JSON-able) goes into ``checkpoint.json``. Returns the snapshot folder.
    A failure (a full disk says "no space left") leaves the previous checkpoint in place."""
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    tree = encode_tree(dict(state), tensors)
    for name in files or {}:
        if name == STATE_FILE or "/" in name or name.startswith("."):
            raise CheckpointError(
                f"checkpoint files: {name!r} is not a plain file name other than {STATE_FILE!r}"
            )
    previous = _pointer_or_none(run)
    number = int(previous["number"]) + 1 if previous else 1
    name = f"{number:06d}"
    snaps = run / SNAPSHOT_DIR
    snaps.mkdir(exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{_TMP_PREFIX}{name}-", dir=snaps))
    try:
        meta = {
            "format": CHECKPOINT_FORMAT,
            "format_version": str(CHECKPOINT_VERSION),
            "tree": json.dumps(tree),
        }
        atomic_save_tensors(tensors, tmp / STATE_FILE, meta)
        for fname, writer in (files or {}).items():
            writer(tmp / fname)
        digests = {
            p.name: _sha256(p) for p in sorted(tmp.iterdir()) if p.is_file() and not p.name.startswith(".")
        }
        final = snaps / name
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        fsync_dir(snaps)
        pointer = {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "package_version": __version__,
            "number": number,
            "snapshot": f"{SNAPSHOT_DIR}/{name}",
            "files": digests,
            "info": dict(info or {}),
        }
        atomic_write_text(run / POINTER_NAME, json.dumps(pointer, indent=1, sort_keys=True) + "\n")
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _no_space(e, run, "a checkpoint") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _clean_snapshots(run, keep=name)
    return final


# ------------------------------------------------------------------------------------- reading
def has_checkpoint(run_dir: str | os.PathLike) -> bool:
    """True when ``run_dir`` holds a committed checkpoint (``checkpoint.json``)."""
    return (Path(run_dir) / POINTER_NAME).is_file()


def _pointer_or_none(run: Path) -> dict | None:
    try:
        return read_pointer(run)
    except CheckpointError:
        return None


def read_json(path: Path, what: str) -> Any:
    """The JSON value of ``path``; :class:`CheckpointError` naming ``what`` and the file if unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise CheckpointError(f"{what} {str(path)!r} is damaged: {type(e).__name__}: {e}") from None


def read_pointer(run_dir: str | os.PathLike) -> dict:
    """The checked ``checkpoint.json`` of ``run_dir``; :class:`CheckpointError` names what is wrong."""
    run = Path(run_dir)
    path = run / POINTER_NAME
    if not path.is_file():
        legacy = run / LEGACY_NAME
        if legacy.exists():
            raise CheckpointError(
                f"{str(legacy)!r} is a checkpoint of an earlier torchrl-ratslam (a torch pickle file): this "
                "version neither reads pickles nor can resume such a run exactly; start the run afresh"
            )
        raise CheckpointError(f"{str(run)!r} holds no {POINTER_NAME}")
    pointer = read_json(path, "checkpoint")
    ok = (
        isinstance(pointer, dict)
        and pointer.get("format") == CHECKPOINT_FORMAT
        and isinstance(pointer.get("files"), dict)
        and isinstance(pointer.get("snapshot"), str)
        and isinstance(pointer.get("number"), int)
        and isinstance(pointer.get("info", {}), dict)
    )
    if not ok:
        raise CheckpointError(f"{str(path)!r} is not a torchrl-ratslam checkpoint record")
    if pointer.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{str(path)!r}: checkpoint format version {pointer.get('format_version')!r}, this package reads "
            f"{CHECKPOINT_VERSION}"
        )
    snap = pointer["snapshot"]
    if Path(snap).parts[:1] != (SNAPSHOT_DIR,) or ".." in Path(snap).parts or len(Path(snap).parts) != 2:
        raise CheckpointError(f"{str(path)!r}: snapshot {snap!r} is not a folder of {SNAPSHOT_DIR}/")
    return pointer


def read_checkpoint(run_dir: str | os.PathLike) -> tuple[dict, dict[str, Path]]:
    """``(state, files)`` of the run's checkpoint: the state tree saved by :func:`write_checkpoint` and the
    paths of its extra files, each checked against its SHA-256 first. Any damage, a missing file or a
    foreign file raises :class:`CheckpointError` (a ``ValueError``) naming the file; nothing is unpickled."""
    run = Path(run_dir)
    pointer = read_pointer(run)
    folder = run / pointer["snapshot"]
    paths: dict[str, Path] = {}
    for name, digest in pointer["files"].items():
        p = folder / str(name)
        if not p.is_file():
            raise CheckpointError(f"checkpoint {str(run / POINTER_NAME)!r}: its file {str(p)!r} is missing")
        if _sha256(p) != digest:
            raise CheckpointError(
                f"checkpoint file {str(p)!r} is damaged (its SHA-256 differs from the record)"
            )
        paths[str(name)] = p
    if STATE_FILE not in paths:
        raise CheckpointError(f"checkpoint {str(run / POINTER_NAME)!r} names no {STATE_FILE}")
    state_path = paths.pop(STATE_FILE)
    try:
        with safe_open(str(state_path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        if meta.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{str(state_path)!r} is not a torchrl-ratslam checkpoint state")
        tree = json.loads(meta["tree"])
    except CheckpointError:
        raise
    except (SafetensorError, OSError, KeyError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(
            f"checkpoint file {str(state_path)!r} is damaged: {type(e).__name__}: {e}"
        ) from None
    state = decode_tree(tree, tensors, f"checkpoint file {str(state_path)!r}")
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint file {str(state_path)!r}: its state is not a mapping")
    return dict(state), paths
