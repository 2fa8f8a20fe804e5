"""A hydra callback that writes the results report of a sweep into its sweep directory.

Register it in a config (the experiment configs do)::

    hydra:
      callbacks:
        sweep_summary:
          _target_: torchrl_ratslam.experiments.sweep_summary.SweepSummary

and ``python -m torchrl_ratslam +experiment=NAME -m ...`` ends by writing ``results.md``,
``sweep_summary.csv`` and ``report_<experiment>.png`` (:mod:`torchrl_ratslam.report`) into
``hydra.sweep.dir``. It never fails the sweep: points without a ``summary.json`` (failed or unfinished)
are listed in ``results.md`` and in the log, and an error of the report itself is logged, not raised.
Hydra skips ``on_multirun_end`` when a point raises; the callback then writes the report when the
process exits, from what the sweep left.

Example:
    >>> import json, tempfile
    >>> from pathlib import Path
    >>> from omegaconf import OmegaConf
    >>> sweep = Path(tempfile.mkdtemp())
    >>> for p in ("0", "1"):
    ...     (sweep / p / ".hydra").mkdir(parents=True)
    >>> _ = (sweep / "0" / "summary.json").write_text(json.dumps({"experiment": "e", "arms": {"a": {}}}))
    >>> SweepSummary(plots=False).on_multirun_end(OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}}))
    >>> sorted(p.name for p in sweep.iterdir() if p.is_file())
    ['results.md', 'sweep_summary.csv']
"""

from __future__ import annotations

import atexit
import logging
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback

__all__ = ["SweepSummary", "summarize_sweep"]

log = logging.getLogger(__name__)


def summarize_sweep(sweep_dir: str | Path, plots: bool = True) -> dict[str, Any]:
    """Write the report of the run directories below ``sweep_dir`` into it; never raises. Returns what it
    did: ``runs`` (run directories reported), ``missing`` (points without a ``summary.json``), ``bad``
    (points whose summary could not be read, with the reason) and ``written`` (file paths), or
    ``error`` (the report's own failure, logged).

    Example:
        >>> summarize_sweep("/no/such/sweep")["error"]
        'sweep directory /no/such/sweep does not exist'
    """
    from torchrl_ratslam import report

    sweep = Path(sweep_dir)
    done: dict[str, Any] = {"runs": [], "missing": [], "bad": [], "written": {}}
    if not sweep.is_dir():
        done["error"] = f"sweep directory {sweep} does not exist"
        log.warning("sweep summary: %s", done["error"])
        return done
    try:
        found, missing = report.find_points(sweep)
        runs = []
        for d in found:
            try:
                runs.append(report.read_run(d))
            except ValueError as e:
                done["bad"].append(f"{d} ({e})")
        done["missing"] = [str(m) for m in missing] + done["bad"]
        done["runs"] = [str(r["dir"]) for r in runs]
        try:
            written = report.write_report(runs, sweep, missing=done["missing"], plots=plots)
        except ValueError as e:  # a malformed results.csv: still write the table, without figures
            log.warning("sweep summary: figures skipped: %s", e)
            written = report.write_report(runs, sweep, missing=done["missing"], plots=False)
        done["written"] = {k: str(v) for k, v in written.items()}
    except Exception as e:  # a report must never fail the sweep
        done["error"] = f"{type(e).__name__}: {e}"
        log.exception("sweep summary of %s failed", sweep)
        return done
    log.info("sweep summary: %d run(s) reported in %s", len(done["runs"]), sweep / "results.md")
    if done["missing"]:
        log.warning("sweep summary: %d point(s) without a summary: %s", len(done["missing"]), done["missing"])
    return done


class SweepSummary(Callback):
    """Hydra callback: at the end of a multirun, :func:`summarize_sweep` of ``hydra.sweep.dir``
    (``plots``: also the figures). If a point raised, hydra does not call ``on_multirun_end``; the
    summary is then written when the process exits.

    Example:
        >>> cb = SweepSummary()
        >>> cb.plots
        True
    """

    def __init__(self, plots: bool = True) -> None:
        self.plots = bool(plots)
        self._pending: str | None = None
        self.last: dict[str, Any] | None = None

    def on_multirun_start(self, config: Any, **kwargs: Any) -> None:
        try:
            self._pending = str(config.hydra.sweep.dir)
        except Exception:
            log.exception("sweep summary: no hydra.sweep.dir in the config")
            return
        atexit.register(self._at_exit)

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        try:
            sweep = str(config.hydra.sweep.dir)
        except Exception:
            log.exception("sweep summary: no hydra.sweep.dir in the config")
            return
        self._pending = None
        atexit.unregister(self._at_exit)
        self.last = summarize_sweep(sweep, plots=self.plots)

    def _at_exit(self) -> None:
        if self._pending is not None:
            sweep, self._pending = self._pending, None
            self.last = summarize_sweep(sweep, plots=self.plots)
