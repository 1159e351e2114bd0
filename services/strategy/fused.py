"""The compact student's members as one network, for inference only.

A five-member :class:`~services.strategy.student.StudentEnsemble` runs about 60 small torch
ops per member; on one CPU thread that overhead, not arithmetic, is most of its latency
(Experiment 1's goal is 10 ms). :func:`fuse` builds an equivalent module that runs them
together:

- each conv's batch norm is folded into its weights (eval-mode statistics);
- the members' first convs, which read the same image, are one conv with all their output
  channels; the later convs are one grouped conv (a group per member);
- the members' linear layers are one batched matrix product.

It computes the same function as the ensemble's ``predict_proba`` (floating-point sums in
another order: probabilities agree to about 1e-6, tested on the shipped checkpoint). Training
and checkpoints stay on the unfused modules; nothing here has gradients.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from services.strategy.student import Student, StudentConfig, StudentEnsemble, StudentNet


def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights and bias of ``bn(conv(x))`` as one conv (batch norm in eval mode)."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = conv.weight * scale[:, None, None, None]
    b = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    return w, (b - bn.running_mean) * scale + bn.bias


def _convs(net: StudentNet) -> list[tuple[torch.Tensor, torch.Tensor]]:
    f = net.features
    return [_fold(f[0], f[1]), _fold(f[3], f[4]), _fold(f[6], f[7])]


class _Stacked(nn.Module):
    """M linear layers applied member by member: [M, N, in] -> [M, N, out]."""

    def __init__(self, layers: list[nn.Linear]) -> None:
        super().__init__()
        self.register_buffer("wt", torch.stack([lin.weight.t() for lin in layers]).contiguous())
        self.register_buffer("b", torch.stack([lin.bias for lin in layers])[:, None, :])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.b, x, self.wt)


class FusedStudent(nn.Module):
    """The members of one student in a single graph (see the module docstring)."""

    def __init__(self, nets: list[StudentNet]) -> None:
        super().__init__()
        self.config: StudentConfig = nets[0].config
        self.m = m = len(nets)
        ref = nets[0]
        self.set_objects = ref.set_objects
        self.n_flat = getattr(ref, "n_flat", 0)
        convs = [_convs(n) for n in nets]
        specs = [(ref.features[i].stride, ref.features[i].padding) for i in (0, 3, 6)]
        self.specs = specs
        for k in range(3):
            self.register_buffer(f"w{k}", torch.cat([c[k][0] for c in convs]).contiguous())
            self.register_buffer(f"b{k}", torch.cat([c[k][1] for c in convs]).contiguous())
        self.pool = nn.AdaptiveAvgPool2d(self.config.grid_hw)
        if self.set_objects:
            self.obj1 = _Stacked([n.per_object[0] for n in nets])
            self.obj2 = _Stacked([n.per_object[2] for n in nets])
        self.ego1 = _Stacked([n.ego[0] for n in nets])
        self.ego2 = _Stacked([n.ego[2] for n in nets])
        self.head1 = _Stacked([n.head[1] for n in nets])
        self.head2 = _Stacked([n.head[3] for n in nets])
        self.log_m = math.log(m)
        self.eval()

    def _image(self, images: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] -> [M, B, c3 * gh * gw], each member's flattened grid."""
        x = images
        for k, (stride, padding) in enumerate(self.specs):
            groups = 1 if k == 0 else self.m
            w, b = getattr(self, f"w{k}"), getattr(self, f"b{k}")
            x = torch.relu_(nn.functional.conv2d(x, w, b, stride, padding, 1, groups))
        x = self.pool(x)  # [B, M * c3, gh, gw]
        bsz = x.shape[0]
        return x.reshape(bsz, self.m, -1).transpose(0, 1)

    def _state(self, state: torch.Tensor) -> torch.Tensor:
        """[B, n_state] -> [M, B, state input of each member]."""
        bsz = state.shape[0]
        if not self.set_objects:
            return state.expand(self.m, bsz, -1)
        flat = state[:, : self.n_flat]
        slots = state[:, self.n_flat :].reshape(bsz, self.config.object_slots, -1)
        mask = slots[:, :, -1:]
        n_slots = slots.shape[1]
        x = slots.reshape(1, bsz * n_slots, -1).expand(self.m, -1, -1)
        enc = torch.relu_(self.obj2(torch.relu_(self.obj1(x))))
        enc = enc.reshape(self.m, bsz, n_slots, -1) * mask
        pooled_max = enc.max(dim=2).values
        pooled_mean = enc.sum(dim=2) / mask.sum(dim=1).clamp(min=1.0)
        return torch.cat([flat.expand(self.m, -1, -1), pooled_max, pooled_mean], dim=2)

    def forward(self, images: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """log(mean of the members' probabilities), [B, |S|], as the ensemble's forward."""
        s = torch.relu_(self.ego2(torch.relu_(self.ego1(self._state(ego)))))
        h = torch.cat([self._image(images), s], dim=2)
        logits = self.head2(torch.relu_(self.head1(h)))  # [M, B, |S|]
        return torch.logsumexp(torch.log_softmax(logits, dim=2), dim=0) - self.log_m

    @torch.inference_mode()
    def predict_proba(self, images: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """pi_sem(s | I, x) for a batch, as the unfused model's ``predict_proba``."""
        return torch.softmax(self(images, ego), dim=1)


@torch.no_grad()
def fuse(model: Student) -> FusedStudent:
    """The inference module of a student (one net or an ensemble); ``model`` is unchanged."""
    nets = list(model.members) if isinstance(model, StudentEnsemble) else [model]
    return FusedStudent(nets)  # type: ignore[arg-type]
