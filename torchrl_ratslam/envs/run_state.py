"""The run state of an env: what an exact resume needs (positions, step counters, random generators).

A class lists its mutable per-run attributes in ``RUN_STATE`` and inherits :class:`RunState`, which gives
``run_state()`` (a copy: numpy arrays, tensors, numpy random generators as their bit-generator state,
and lists / dicts of those) and ``load_run_state(state)`` (checked against the current attributes first:
same keys, shapes and dtypes, so a wrong state changes nothing). The training loop's checkpoints call
them on the base env (:class:`~torchrl_ratslam.experiments.training.TrainingLoop`); an env of your own
gets an exact resume by doing the same.

Example:
    >>> import numpy as np
    >>> class Walker(RunState):
    ...     RUN_STATE = ("pos", "rng")
    ...     def __init__(self):
    ...         self.pos, self.rng = np.zeros(2, dtype=np.int64), np.random.default_rng(0)
    >>> w = Walker()
    >>> saved = w.run_state()
    >>> first = w.rng.integers(100)
    >>> w.pos += 3
    >>> w.load_run_state(saved)
    >>> w.pos.tolist(), bool(w.rng.integers(100) == first)
    ([0, 0], True)
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["RunState"]


def _capture(value: Any) -> Any:
    if isinstance(value, np.random.Generator):
        return {"bit_generator": type(value.bit_generator).__name__, "state": value.bit_generator.state}
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, (list, tuple)):
        return [_capture(v) for v in value]
    if isinstance(value, dict):
        return {k: _capture(v) for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str, np.generic)):
        return value
    raise TypeError(f"run state: cannot capture a {type(value).__name__}")


def _check(current: Any, saved: Any, where: str) -> None:
    """Raise ``ValueError`` (naming ``where``) unless ``saved`` fits ``current``."""
    if isinstance(current, np.random.Generator):
        kind = type(current.bit_generator).__name__
        if not (isinstance(saved, dict) and saved.get("bit_generator") == kind):
            raise ValueError(f"{where}: expected the state of a {kind} generator")
        return
    if isinstance(current, (np.ndarray, torch.Tensor)):
        kind = np.ndarray if isinstance(current, np.ndarray) else torch.Tensor
        if not isinstance(saved, (np.ndarray, torch.Tensor)):
            raise ValueError(f"{where}: expected an array, got {type(saved).__name__}")
        arr = saved.numpy() if isinstance(saved, torch.Tensor) and kind is np.ndarray else saved
        if tuple(arr.shape) != tuple(current.shape) or str(arr.dtype) != str(current.dtype):
            raise ValueError(
                f"{where}: expected shape {tuple(current.shape)} and dtype {current.dtype}, got "
                f"{tuple(arr.shape)} {arr.dtype}"
            )
        return
    if isinstance(current, (list, tuple)):
        if not isinstance(saved, (list, tuple)) or len(saved) != len(current):
            raise ValueError(f"{where}: expected a list of {len(current)}")
        for i, (c, s) in enumerate(zip(current, saved)):
            _check(c, s, f"{where}[{i}]")
        return
    if isinstance(current, dict):
        if not isinstance(saved, dict) or set(saved) != set(current):
            raise ValueError(f"{where}: expected the keys {sorted(current)}")
        for k in current:
            _check(current[k], saved[k], f"{where}.{k}")
        return
    if current is not None and saved is not None and type(saved) is not type(current):
        raise ValueError(f"{where}: expected a {type(current).__name__}, got {type(saved).__name__}")


def _restore(current: Any, saved: Any) -> Any:
    if isinstance(current, np.random.Generator):
        bitgen = type(current.bit_generator)()
        bitgen.state = saved["state"]
        return np.random.Generator(bitgen)
    if isinstance(current, np.ndarray):
        arr = saved.numpy() if isinstance(saved, torch.Tensor) else saved
        return np.array(arr, dtype=current.dtype, copy=True)
    if isinstance(current, torch.Tensor):
        t = torch.as_tensor(saved)
        return t.to(device=current.device, dtype=current.dtype).clone()
    if isinstance(current, (list, tuple)):
        out = [_restore(c, s) for c, s in zip(current, saved)]
        return out if isinstance(current, list) else tuple(out)
    if isinstance(current, dict):
        return {k: _restore(current[k], saved[k]) for k in current}
    if current is None:
        return _capture(saved)
    return saved


class RunState:
    """Mixin: ``run_state()`` / ``load_run_state(state)`` over the attributes named in ``RUN_STATE``
    (see the module docstring)."""

    RUN_STATE: tuple[str, ...] = ()

    def run_state(self) -> dict[str, Any]:
        """A copy of every ``RUN_STATE`` attribute (random generators as their state)."""
        return {name: _capture(getattr(self, name)) for name in self.RUN_STATE}

    def load_run_state(self, state: dict[str, Any]) -> None:
        """Install a :meth:`run_state`; everything is checked first, so a mismatch changes nothing."""
        owner = type(self).__name__
        if not isinstance(state, dict) or set(state) != set(self.RUN_STATE):
            got = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"{owner}.load_run_state: expected the keys {sorted(self.RUN_STATE)}, got {got}")
        for name in self.RUN_STATE:
            _check(getattr(self, name), state[name], f"{owner} run state {name!r}")
        for name in self.RUN_STATE:
            setattr(self, name, _restore(getattr(self, name), state[name]))
