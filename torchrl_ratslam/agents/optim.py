"""Adam for batched parameter blocks ``(B, G, P)``: B agents, G independently stepped networks.

Each of the ``B * G`` blocks (one network of one agent) is its own Adam parameter with its own step
count, stepped by PyTorch's fused Adam kernel (one pass over the memory). A block that gets no training
sample in a replay is left untouched (no moment decay, no step), just as a Keras network of CoBeL-RL
that is not called with ``train_on_batch``. Defaults follow Keras (lr 1e-3, betas (0.9, 0.999),
eps 1e-7); the update is PyTorch's Adam formula (eps added to ``sqrt(v_hat)``).
"""

from __future__ import annotations

import torch
from torch import nn


class BlockAdam(nn.Module):
    """Adam over one ``(B, G, P)`` parameter tensor with per-(agent, block) step counts.

    Args:
        shape: ``(B, G, P)``.
        lr, betas, eps: Adam hyper-parameters.

    Example:
        >>> p = torch.zeros(2, 3, 5)
        >>> opt = BlockAdam(p.shape)
        >>> opt.step(p, torch.ones_like(p), active=torch.tensor([[True, False, True]] * 2))
        >>> p[0, 0, 0].item() < 0 and p[0, 1, 0].item() == 0, opt.steps[0].tolist()
        (True, [1.0, 0.0, 1.0])
        >>> BlockAdam.step_many([opt], [p], [torch.ones_like(p)], [None])  # several at once
        >>> opt.steps[0].tolist()
        [2.0, 1.0, 2.0]
    """

    def __init__(
        self,
        shape: tuple[int, int, int],
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-7,
        dtype=torch.float32,
        device=None,
    ) -> None:
        super().__init__()
        if not lr > 0:
            raise ValueError(f"lr: expected > 0, got {lr}")
        if not (0 <= betas[0] < 1 and 0 <= betas[1] < 1):
            raise ValueError(f"betas: expected both in [0, 1), got {betas}")
        if not eps > 0:
            raise ValueError(f"eps: expected > 0, got {eps}")
        if len(shape) != 3:
            raise ValueError(f"shape: expected (B, G, P), got {tuple(shape)}")
        self.lr, self.beta1, self.beta2, self.eps = float(lr), float(betas[0]), float(betas[1]), float(eps)
        b, g, p = shape
        self.register_buffer("exp_avg", torch.zeros(b, g, p, dtype=dtype, device=device))
        self.register_buffer("exp_avg_sq", torch.zeros(b, g, p, dtype=dtype, device=device))
        self.register_buffer("steps", torch.zeros(b, g, dtype=torch.float32, device=device))
        self._lists = None

    def _block_lists(self, param: torch.Tensor, grad: torch.Tensor):
        key = (
            param.data_ptr(),
            grad.data_ptr(),
            self.exp_avg.data_ptr(),
            self.exp_avg_sq.data_ptr(),
            self.steps.data_ptr(),
            tuple(param.shape),
        )
        if self._lists is None or self._lists[0] != key:
            b, g, p = param.shape
            self._lists = (
                key,
                [list(t.view(b * g, p).unbind()) for t in (param, grad, self.exp_avg, self.exp_avg_sq)]
                + [list(self.steps.view(-1).unbind())],
            )
        return self._lists[1]

    def _check(self, param: torch.Tensor, grad: torch.Tensor) -> None:
        if param.shape != self.exp_avg.shape or grad.shape != param.shape:
            raise ValueError(
                f"param/grad: expected shape {tuple(self.exp_avg.shape)}, "
                f"got {tuple(param.shape)} / {tuple(grad.shape)}"
            )
        if not (param.is_contiguous() and grad.is_contiguous()):
            raise ValueError("param/grad: expected contiguous (B, G, P) blocks")

    def _prepare(self, param: torch.Tensor, grad: torch.Tensor, active: torch.Tensor | None):
        """Advance the step counts of the active blocks; per-block lists of the blocks to update."""
        lists = self._block_lists(param, grad)
        if active is None:
            self.steps.add_(1.0)
            return lists
        keep = active.reshape(-1).tolist()  # one host read; the common case is "all active"
        if all(keep):
            self.steps.add_(1.0)
            return lists
        self.steps.add_(active.reshape(self.steps.shape).to(self.steps.dtype))
        return [[t for t, k in zip(lst, keep) if k] for lst in lists]

    def hyper_parameters(self) -> tuple[float, float, float, float]:
        return self.lr, self.beta1, self.beta2, self.eps

    @staticmethod
    def _fused(lists, lr: float, beta1: float, beta2: float, eps: float) -> None:
        ps, gs, ms, vs, ss = lists
        if not ps:
            return
        torch._fused_adam_(
            ps,
            gs,
            ms,
            vs,
            [],
            ss,
            amsgrad=False,
            lr=lr,
            beta1=beta1,
            beta2=beta2,
            weight_decay=0.0,
            eps=eps,
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )

    @torch.no_grad()
    def step(self, param: torch.Tensor, grad: torch.Tensor, active: torch.Tensor | None = None) -> None:
        """In-place update of ``param`` (B, G, P) from ``grad`` (B, G, P); ``active`` (B, G) bool."""
        self._check(param, grad)
        self._fused(self._prepare(param, grad, active), *self.hyper_parameters())

    @staticmethod
    @torch.no_grad()
    def step_many(optimizers, params, grads, actives) -> None:
        """:meth:`step` of several optimizers; those with equal hyper-parameters share one fused kernel
        call (validation of every optimizer happens before any state changes)."""
        for opt, p, g in zip(optimizers, params, grads, strict=True):
            opt._check(p, g)
        groups: dict[tuple, list] = {}
        for opt, p, g, act in zip(optimizers, params, grads, actives, strict=True):
            lists = opt._prepare(p, g, act)
            acc = groups.setdefault(opt.hyper_parameters() + (p.dtype, p.device), [[], [], [], [], []])
            for dst, src in zip(acc, lists):
                dst.extend(src)
        for key, lists in groups.items():
            BlockAdam._fused(lists, *key[:4])

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("exp_avg", "exp_avg_sq", "steps"):
            key = prefix + name
            if key in state_dict and state_dict[key].shape != getattr(self, name).shape:
                setattr(self, name, torch.empty_like(state_dict[key], device=getattr(self, name).device))
        self._lists = None
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
