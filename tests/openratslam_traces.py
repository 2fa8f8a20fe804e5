"""Readers for the OpenRatSLAM reference traces in ``tests/data/openratslam`` (format: README.md there).

* :func:`read_bin`: an input file (``*.bin`` or ``*.bin.gz``) -> :class:`TraceInput` of numpy arrays.
* :func:`read_out`: an output file (``*.out``) -> dict of numpy columns.
* :func:`read_ini`: an OpenRatSLAM config (``*.ini``) -> :class:`RatSLAMConfig`.

Example:
    >>> from openratslam_traces import TRACE_DIR, read_bin, read_out
    >>> inp = read_bin(TRACE_DIR / "pc_views_n9.bin")
    >>> inp.n, inp.images is None, bool(inp.has_view.all())
    (58, True, True)
    >>> out = read_out(TRACE_DIR / "pc_views_n9.out")
    >>> len(out["frame"]) == inp.n, out["EXP"].shape
    (True, (13, 5))
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchrl_ratslam.ratslam import RatSLAMConfig

__all__ = ["TRACE_DIR", "TraceInput", "read_bin", "read_out", "read_ini", "OUT_COLUMNS", "NO_TEMPLATE_ERR"]

TRACE_DIR = Path(__file__).resolve().parent / "data" / "openratslam"
MAGIC = 0x52534C31
OUT_COLUMNS = tuple(
    "frame vt vt_rad lv_err pc_x pc_y pc_th action exp_id num_exps num_links injected".split()
)
_INT_COLUMNS = {"frame", "vt", "action", "exp_id", "num_exps", "num_links"}
NO_TEMPLATE_ERR = 1.7e308  # ``lv_err`` above this: OpenRatSLAM had no template to compare with (DBL_MAX)


@dataclass
class TraceInput:
    """Per-frame inputs of one trace (``N`` frames).

    ``images (N, H, W) uint8`` or None when no frame carries an image (rows of frames without an image
    are zero; see ``has_image``); ``vt_id (N,) int64`` and ``vt_rad (N,) float64`` the scripted view
    (``-1`` / ``nan`` where ``has_view`` is False); ``vtrans, vrot, dt (N,) float64`` the odometry."""

    width: int
    height: int
    has_image: np.ndarray
    images: np.ndarray | None
    has_view: np.ndarray
    vt_id: np.ndarray
    vt_rad: np.ndarray
    vtrans: np.ndarray
    vrot: np.ndarray
    dt: np.ndarray

    @property
    def n(self) -> int:
        return int(self.dt.shape[0])


def read_bin(path: str | Path) -> TraceInput:
    """Parse an input trace (gzip-compressed when the name ends in ``.gz``)."""
    path = Path(path)
    raw = path.read_bytes()
    if path.suffix == ".gz":
        raw = gzip.decompress(raw)
    head = np.frombuffer(raw, dtype="<i4", count=4)
    if int(head[0]) != MAGIC:
        raise ValueError(f"read_bin: {path.name} has magic {int(head[0]):#x}, expected {MAGIC:#x}")
    W, H, N = (int(v) for v in head[1:])
    has_image = np.zeros(N, dtype=bool)
    has_view = np.zeros(N, dtype=bool)
    vt_id = np.full(N, -1, dtype=np.int64)
    vt_rad = np.full(N, np.nan)
    odo = np.zeros((N, 3))
    images = np.zeros((N, H, W), dtype=np.uint8) if W * H > 0 else None
    pos = 16
    for i in range(N):
        flag = int(np.frombuffer(raw, "<i4", 1, pos)[0])
        pos += 4
        if flag & ~3:
            raise ValueError(f"read_bin: {path.name} frame {i} has flag {flag}, expected bits 0 and 1 only")
        if flag & 1:
            if images is None:
                raise ValueError(f"read_bin: {path.name} frame {i} has an image but W*H = 0")
            images[i] = np.frombuffer(raw, np.uint8, W * H, pos).reshape(H, W)
            has_image[i] = True
            pos += W * H
        if flag & 2:
            vt_id[i] = int(np.frombuffer(raw, "<i4", 1, pos)[0])
            vt_rad[i] = float(np.frombuffer(raw, "<f8", 1, pos + 4)[0])
            has_view[i] = True
            pos += 12
        odo[i] = np.frombuffer(raw, "<f8", 3, pos)
        pos += 24
    if pos != len(raw):
        raise ValueError(f"read_bin: {path.name} has {len(raw) - pos} trailing bytes after {N} frames")
    return TraceInput(
        width=W,
        height=H,
        has_image=has_image,
        images=images if has_image.any() else None,
        has_view=has_view,
        vt_id=vt_id,
        vt_rad=vt_rad,
        vtrans=odo[:, 0].copy(),
        vrot=odo[:, 1].copy(),
        dt=odo[:, 2].copy(),
    )


def read_out(path: str | Path) -> dict[str, np.ndarray]:
    """Parse an output trace: one numpy column ``(N,)`` per header name (integer columns as int64).

    Files of the experience-map runs end with ``EXP`` and ``LINK`` rows (final map, not described in the
    trace README); they come back as ``out["EXP"] (n_exp, 5)`` and ``out["LINK"] (n_link, 6)`` float64
    arrays of the numbers after the tag, in file order (first number: the id), empty when absent."""
    path = Path(path)
    lines = path.read_text().splitlines()
    header = lines[0].lstrip("#").split() if lines else []
    if tuple(header) != OUT_COLUMNS:
        raise ValueError(f"read_out: {path.name} has columns {header}, expected {list(OUT_COLUMNS)}")
    rows: list[list[float]] = []
    tagged: dict[str, list[list[float]]] = {"EXP": [], "LINK": []}
    for k, line in enumerate(lines[1:], start=2):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if parts[0] in tagged:
            tagged[parts[0]].append([float(v) for v in parts[1:]])
            continue
        if len(parts) != len(OUT_COLUMNS):
            raise ValueError(
                f"read_out: {path.name} line {k} has {len(parts)} fields, expected {len(OUT_COLUMNS)}"
            )
        rows.append([float(v) for v in parts])
    data = np.asarray(rows, dtype=np.float64).reshape(-1, len(OUT_COLUMNS))
    out = {
        name: (data[:, j].astype(np.int64) if name in _INT_COLUMNS else data[:, j].copy())
        for j, name in enumerate(OUT_COLUMNS)
    }
    for tag, width in (("EXP", 5), ("LINK", 6)):
        out[tag] = np.asarray(tagged[tag], dtype=np.float64).reshape(-1, width)
    return out


def read_ini(path: str | Path, **overrides) -> RatSLAMConfig:
    """An OpenRatSLAM config file as :class:`RatSLAMConfig` (keys not in the file keep the defaults)."""
    return RatSLAMConfig.from_openratslam_file(path, **overrides)
