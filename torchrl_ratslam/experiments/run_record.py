"""A run directory's own record: what a run was started with, so ``resume=true`` continues exactly that run.

The main job writes ``run.json`` into its run directory before any work: the resolved config and the
command-line overrides. ``resume=true`` (see :mod:`torchrl_ratslam.train`) reads it back, so a user does
not repeat the overrides: the run's own overrides come first, then the ones given now (a key given
again takes its new value). Only :data:`RESUMABLE_CHANGES` may differ from the record; any other
difference is refused before anything loads, listing every key with both values. A run killed before
its first checkpoint has a record but no checkpoint: resuming it starts it from its beginning, which is
exact too.

Outputs derived from the checkpoint (``results.csv``, the TorchRL CSV logs) are written or trimmed here
so that a resumed run leaves the same files as an uninterrupted one.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from torchrl_ratslam.experiments.run_record import merged_overrides, read_run_record, write_run_record
    >>> out = Path(tempfile.mkdtemp())
    >>> write_run_record(out, {"trials": 2, "env": {"layout": "tolman"}}, ["env=tolman", "trials=2"])
    >>> merged_overrides(read_run_record(out), ["trials=5"])
    ['env=tolman', 'trials=5']
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

from torchrl_ratslam import __version__
from torchrl_ratslam.experiments.checkpoint import LEGACY_NAME, atomic_write_text, read_json

__all__ = [
    "RESUMABLE_CHANGES",
    "RUN_RECORD",
    "config_differences",
    "merged_overrides",
    "read_run_record",
    "results_csv",
    "trim_csv_logs",
    "write_if_changed",
    "write_run_record",
]

RUN_RECORD = "run.json"
#: keys a resumed run may change (more trials, output options); every other key must match the record
RESUMABLE_CHANGES = ("trials", "checkpoint_every", "resume", "progress", "plots", "logger", "threads")
_FORMAT = "torchrl_ratslam.run"


def write_run_record(out: Path, config: dict, overrides: list[str]) -> None:
    """Write (atomically) ``run.json``: the resolved ``config`` and the command-line ``overrides``."""
    out.mkdir(parents=True, exist_ok=True)
    record = {"format": _FORMAT, "package_version": __version__, "config": config, "overrides": overrides}
    atomic_write_text(out / RUN_RECORD, json.dumps(record, indent=1, sort_keys=True) + "\n")


def read_run_record(out: Path) -> dict:
    """The checked ``run.json`` of ``out``; ``ValueError`` saying why there is nothing to resume."""
    path = out / RUN_RECORD
    if not path.is_file():
        legacy = out / LEGACY_NAME
        why = (
            f"{str(legacy)!r} is a checkpoint of an earlier torchrl-ratslam (a torch pickle file), which "
            "this version neither reads nor can resume exactly"
            if legacy.exists()
            else f"{str(out)!r} holds no {RUN_RECORD} (no run was started there)"
        )
        raise ValueError(
            f"resume=true: nothing to resume: {why}; pass the run directory of an earlier run "
            "(hydra.run.dir=...) or leave resume=false to start afresh"
        )
    record = read_json(path, "run record")
    ok = (
        isinstance(record, dict)
        and record.get("format") == _FORMAT
        and isinstance(record.get("config"), dict)
        and isinstance(record.get("overrides"), list)
        and all(isinstance(o, str) for o in record["overrides"])
    )
    if not ok:
        raise ValueError(f"{str(path)!r} is not a torchrl-ratslam run record")
    return record


def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def merged_overrides(record: dict, overrides: list[str]) -> list[str]:
    """The record's overrides updated by ``overrides`` (same key: the new one wins, in the old place)."""
    merged = {_key(o): o for o in record["overrides"]}
    merged.update({_key(o): o for o in overrides if _key(o) != "resume"})
    return list(merged.values())


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


#: keys added to the run config after runs were recorded, with the value their absence meant: a record
#: without the key matches a config that has that value
ADDED_KEYS = {"transform.initial_map": None}


def config_differences(saved: dict, config: dict) -> list[str]:
    """``"key: run has A, now B"`` for every key outside :data:`RESUMABLE_CHANGES` that differs (a key of
    :data:`ADDED_KEYS` missing from ``saved`` counts as its value there)."""
    now, before = _flat(config), _flat(saved)
    missing = "<absent>"
    keys = sorted((set(now) | set(before)) - set(RESUMABLE_CHANGES))
    before = {k: before.get(k, ADDED_KEYS.get(k, missing)) for k in keys}
    return [
        f"{k}: run has {before[k]!r}, now {now.get(k, missing)!r}"
        for k in keys
        if now.get(k, missing) != before[k]
    ]


def results_csv(rows: list[dict]) -> str:
    """The text of ``results.csv`` (one row per simulation and completed trial)."""
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["env", "trial"])
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def write_if_changed(path: Path, text: str) -> None:
    """Write ``text`` atomically unless ``path`` already holds exactly it (then the file is untouched)."""
    try:
        if path.read_text() == text:
            return
    except (OSError, UnicodeDecodeError):
        pass
    atomic_write_text(path, text)


def trim_csv_logs(folder: Path, logged: int) -> None:
    """Drop the rows of step >= ``logged`` (and any torn last line) from TorchRL CSV scalar logs under
    ``folder``: rows a killed run wrote after its last checkpoint, which the resumed run writes again.
    A header line (``trial,<name>``, see :mod:`~torchrl_ratslam.experiments.csv_logs`) is kept."""
    from torchrl_ratslam.experiments.csv_logs import STEP_COLUMN

    for path in sorted(folder.rglob("scalars/*.csv")):
        kept = []
        for i, line in enumerate(path.read_text().splitlines(keepends=True)):
            if i == 0 and line.startswith(f"{STEP_COLUMN},") and line.endswith("\n"):
                kept.append(line)
                continue
            step, _, value = line.partition(",")
            try:
                float(value)
                whole = line.endswith("\n") and int(step) < logged
            except ValueError:
                whole = False
            if whole:
                kept.append(line)
        write_if_changed(path, "".join(kept))
