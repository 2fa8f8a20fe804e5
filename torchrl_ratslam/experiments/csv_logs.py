"""TorchRL's CSV logger with a header line in every scalar file (``trial,<name>``), so the logs of a run
read with any CSV reader without knowing their layout.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> logger = HeaderCSVLogger(exp_name="train", log_dir=tempfile.mkdtemp())
    >>> logger.log_scalar("escape_latency", 812.5, step=0)
    >>> logger.log_scalar("escape_latency", 640.0, step=1)
    >>> print((Path(logger.experiment.log_dir) / "scalars" / "escape_latency.csv").read_text(), end="")
    trial,escape_latency
    0,812.5
    1,640.0
"""

from __future__ import annotations

import os

from torchrl.record.loggers.csv import CSVExperiment, CSVLogger

__all__ = ["HeaderCSVLogger", "HeaderCSVExperiment", "STEP_COLUMN"]

#: the name of the first column (the logger's step: the trial, or the trial row of an experiment)
STEP_COLUMN = "trial"


class HeaderCSVExperiment(CSVExperiment):
    """:class:`~torchrl.record.loggers.csv.CSVExperiment` that starts every new or empty scalar file
    with ``trial,<name>`` (a file that already has lines, e.g. when a run resumes, is appended to).

    Example:
        >>> import tempfile
        >>> exp = HeaderCSVExperiment(tempfile.mkdtemp())
        >>> exp.add_scalar("reward", 1.5, 0)
    """

    def add_scalar(self, name: str, value: float, global_step: int | None = None):
        path = os.path.join(self.log_dir, "scalars", f"{name}.csv")
        if path not in self.files and (not os.path.isfile(path) or os.path.getsize(path) == 0):
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "w") as f:
                f.write(f"{STEP_COLUMN},{name}\n")
        return super().add_scalar(name, value, global_step)


class HeaderCSVLogger(CSVLogger):
    """:class:`~torchrl.record.loggers.csv.CSVLogger` writing :class:`HeaderCSVExperiment` files (the
    run's ``train/scalars/*.csv``).

    Example:
        >>> import tempfile
        >>> type(HeaderCSVLogger(exp_name="train", log_dir=tempfile.mkdtemp()).experiment).__name__
        'HeaderCSVExperiment'
    """

    def _create_experiment(self) -> HeaderCSVExperiment:
        log_dir = str(os.path.join(self.log_dir, self.exp_name))
        return HeaderCSVExperiment(log_dir, video_format=self.video_format, video_fps=self.video_fps)
