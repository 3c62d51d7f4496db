"""Adam over named parameter tensors, with the row surgery densification needs.

torch.optim.Adam keeps its state keyed by tensor identity, which densification replaces; this
one keys it by name, so appending and removing Gaussians (rows) is a plain tensor operation and
the whole state saves to safetensors. The update is Adam's (Kingma & Ba), as torch applies it.
"""

from __future__ import annotations

import torch


class Adam:
    def __init__(self, params: dict[str, torch.Tensor], lrs: dict[str, float], betas=(0.9, 0.999), eps=1e-15):
        self.lrs = dict(lrs)
        self.betas = betas
        self.eps = eps
        self.m = {k: torch.zeros_like(p) for k, p in params.items()}
        self.v = {k: torch.zeros_like(p) for k, p in params.items()}
        self.steps = {k: 0 for k in params}

    @torch.no_grad()
    def step(self, params: dict[str, torch.Tensor]) -> None:
        b1, b2 = self.betas
        for k, p in params.items():
            if p.grad is None:
                continue
            g = p.grad
            self.steps[k] += 1
            t = self.steps[k]
            m, v = self.m[k], self.v[k]
            m.mul_(b1).add_(g, alpha=1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            bc1, bc2 = 1 - b1**t, 1 - b2**t
            denom = (v / bc2).sqrt_().add_(self.eps)
            p.addcdiv_(m, denom, value=-self.lrs[k] / bc1)

    def append(self, n_new: int) -> None:
        """New rows (Gaussians) start with zero moments."""
        for k in self.m:
            shape = (n_new,) + tuple(self.m[k].shape[1:])
            self.m[k] = torch.cat([self.m[k], self.m[k].new_zeros(shape)])
            self.v[k] = torch.cat([self.v[k], self.v[k].new_zeros(shape)])

    def keep(self, mask: torch.Tensor) -> None:
        for k in self.m:
            self.m[k] = self.m[k][mask]
            self.v[k] = self.v[k][mask]

    def reset_rows(self, name: str) -> None:
        """Zero the moments of one parameter (after its values were reset, as 3DGS does for opacity)."""
        self.m[name].zero_()
        self.v[name].zero_()

    def state_tensors(self, prefix: str = "adam.") -> dict[str, torch.Tensor]:
        out = {}
        for k in self.m:
            out[f"{prefix}m.{k}"] = self.m[k]
            out[f"{prefix}v.{k}"] = self.v[k]
            out[f"{prefix}step.{k}"] = torch.tensor([self.steps[k]], dtype=torch.int64)
        return out

    def load_state_tensors(self, tensors: dict[str, torch.Tensor], device, prefix: str = "adam.") -> None:
        for k in self.m:
            self.m[k] = tensors[f"{prefix}m.{k}"].to(device)
            self.v[k] = tensors[f"{prefix}v.{k}"].to(device)
            self.steps[k] = int(tensors[f"{prefix}step.{k}"][0])
