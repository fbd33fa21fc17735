"""Real-NVP (Dinh et al. 2017) on the 128-d embedding, in plain torch.

Each affine coupling splits its input by slicing into a conditioning half and a transformed
half; an MLP (two hidden layers, width 256) of the first gives a log-scale s and a shift t
for the second: z2 = x2 * exp(s) + t, with s = clamp * tanh(raw / clamp) bounded so that
training cannot blow up, and log|det| = sum(s). Before every coupling a fixed permutation
(a registered buffer) reorders the vector: halves swapped before odd couplings (so the
halves alternate, as the paper's code does) and a fixed random shuffle before the even
ones after the first, so every feature is mixed with every other. The last layer of every
MLP starts at zero, so an untrained flow is the identity.

Everything acts per vector, (N, D) -> (N, D): a (B, D, h, w) feature map is scored by
viewing it as (B * h * w, D) (see ``FlowHead``). ``FlowHead.nll_rows`` is the fast form of
``nll`` for the many rows of a frame: per coupling one GEMM chain (``addmm``) on transposed
weights, the scale and shift from one fused MLP output, the split done by slicing, all in
cache-sized row blocks of ``FLOW_BLOCK``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

#: Width of the coupling MLPs (2 x 128 in the authors' code).
HIDDEN = 256
#: Bound on the log-scale of every coupling.
SCALE_CLAMP = 2.0
#: Seed of the fixed shuffles (an architecture constant; the buffers are saved anyway).
_PERM_SEED = 1234
_LOG_2PI = math.log(2.0 * math.pi)
#: Rows of (N, 128) vectors per block of the dense GEMM chain (~1-2 MB working set).
FLOW_BLOCK = 2048


def _permutation(index: int, dim: int) -> torch.Tensor:
    """Fixed permutation applied before coupling ``index``."""
    if index == 0:
        return torch.arange(dim)
    if index % 2 == 1:
        return torch.roll(torch.arange(dim), dim // 2)
    return torch.randperm(dim, generator=torch.Generator().manual_seed(_PERM_SEED + index))


@dataclass(frozen=True)
class _CouplingPlan:
    """One coupling's weights laid out for ``FlowHead.nll_rows`` (transposed, detached)."""

    perm: torch.Tensor | None  # None: identity
    split: int
    w1: torch.Tensor  # (split, hidden) = W1^T
    b1: torch.Tensor
    w2: torch.Tensor
    b2: torch.Tensor
    w3: torch.Tensor  # (hidden, 2 * (D - split)): [scale | shift] outputs, fused
    b3: torch.Tensor
    clamp: float


def bad_permutation(tensors: dict[str, torch.Tensor]) -> str | None:
    """The name of the first coupling buffer among a state dict's ``tensors`` (already of
    the architecture's names, shapes and dtypes) that is not a permutation of 0..D-1, or
    whose ``inv_perm`` is not its inverse; None when all are. A damaged or edited file
    would otherwise index out of bounds, or score wrongly."""
    for name, perm in tensors.items():
        if not name.endswith(".perm"):
            continue
        identity = torch.arange(perm.numel())
        if not torch.equal(torch.sort(perm).values, identity):
            return name
        inverse = name.removesuffix("perm") + "inv_perm"
        if not torch.equal(tensors[inverse][perm], identity):
            return inverse
    return None


class AffineCoupling(nn.Module):
    """Permute, then x = [x1, x2] -> [x1, x2 * exp(s(x1)) + t(x1)]; (N, D) -> (N, D)."""

    def __init__(self, dim: int, index: int, hidden: int = HIDDEN,
                 scale_clamp: float = SCALE_CLAMP) -> None:
        super().__init__()
        self.split = dim // 2
        self.scale_clamp = scale_clamp
        perm = _permutation(index, dim)
        self.register_buffer("perm", perm)
        self.register_buffer("inv_perm", torch.argsort(perm))
        self.net = nn.Sequential(
            nn.Linear(self.split, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, 2 * (dim - self.split)),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def _scale_shift(self, x1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s, t = self.net(x1).chunk(2, dim=-1)
        return self.scale_clamp * torch.tanh(s / self.scale_clamp), t

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, D) -> (z (N, D), log|det dz/dx| (N,))."""
        x = x[:, self.perm]
        x1, x2 = x[:, :self.split], x[:, self.split:]
        s, t = self._scale_shift(x1)
        return torch.cat([x1, x2 * torch.exp(s) + t], dim=1), s.sum(dim=1)

    def plan(self) -> _CouplingPlan:
        """Transposed, detached weights of this coupling for the dense GEMM chain."""
        lin = [self.net[0], self.net[2], self.net[4]]
        perm = self.perm
        identity = bool(torch.equal(perm, torch.arange(perm.numel(), device=perm.device)))
        return _CouplingPlan(
            perm=None if identity else perm.clone(), split=int(self.split),
            w1=lin[0].weight.detach().t().contiguous(), b1=lin[0].bias.detach().clone(),
            w2=lin[1].weight.detach().t().contiguous(), b2=lin[1].bias.detach().clone(),
            w3=lin[2].weight.detach().t().contiguous(), b3=lin[2].bias.detach().clone(),
            clamp=float(self.scale_clamp))

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        """(N, D) -> x with forward(x)[0] == z."""
        z1, z2 = z[:, :self.split], z[:, self.split:]
        s, t = self._scale_shift(z1)
        x = torch.cat([z1, (z2 - t) * torch.exp(-s)], dim=1)
        return x[:, self.inv_perm]


class RealNVP(nn.Module):
    """A stack of affine couplings with a standard normal prior on z = g(y)."""

    def __init__(self, dim: int, n_couplings: int = 6, hidden: int = HIDDEN,
                 scale_clamp: float = SCALE_CLAMP) -> None:
        super().__init__()
        self.dim = dim
        self.couplings = nn.ModuleList(
            AffineCoupling(dim, i, hidden, scale_clamp) for i in range(n_couplings))

    def forward(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, D) -> (z = g(y) (N, D), log|det dg/dy| (N,))."""
        logdet = y.new_zeros(y.shape[0])
        for coupling in self.couplings:
            y, ld = coupling(y)
            logdet = logdet + ld
        return y, logdet

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        """(N, D) -> y = g^-1(z)."""
        for coupling in reversed(self.couplings):
            z = coupling.inverse(z)
        return z

    def log_prob(self, y: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (N,) log p(y) = log N(g(y); 0, I) + log|det dg/dy|."""
        z, logdet = self(y)
        return -0.5 * (z.square().sum(dim=1) + self.dim * _LOG_2PI) + logdet


class FlowHead(nn.Module):
    """Standardise the embedding with stored statistics, then Real-NVP; scores -log p(y).

    The mean and std are buffers (saved with the model), so an exported model scores as in
    training; the constant log|det| of the standardisation is included, so ``nll`` is the
    true negative log-density of y.
    """

    def __init__(self, dim: int, n_couplings: int = 6, hidden: int = HIDDEN,
                 scale_clamp: float = SCALE_CLAMP) -> None:
        super().__init__()
        self.flow = RealNVP(dim, n_couplings, hidden, scale_clamp)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def set_standardisation(self, y: torch.Tensor) -> None:
        """Store mean and std of (N, D) embeddings (std floored to stay invertible)."""
        std = y.std(dim=0)
        self.mean.copy_(y.mean(dim=0))
        self.std.copy_(std.clamp_min(1e-6 * float(std.max()) + 1e-12))

    def nll(self, y: torch.Tensor) -> torch.Tensor:
        """-log p(y): (B, D) -> (B,), or a (B, D, h, w) map -> (B, h, w), per vector."""
        vectors = y.movedim(1, -1)
        flat = vectors.reshape(-1, vectors.shape[-1])
        log_p = self.flow.log_prob((flat - self.mean) / self.std) - self.std.log().sum()
        return -log_p.reshape(vectors.shape[:-1])

    def nll_rows(self, y: torch.Tensor, block: int = FLOW_BLOCK) -> torch.Tensor:
        """``nll`` of (N, D) float32 embedding rows -> (N,), the fast dense form.

        Standardise, then per coupling one GEMM chain (``addmm``: D/2 -> 256 -> 256 ->
        [scale | shift]) on the conditioning half, in row blocks of ``block`` vectors so
        that the element-wise work stays in cache. Call without autograd.
        """
        couplings = [c.plan() for c in self.flow.couplings]
        inv_std = (1.0 / self.std).detach().clone()
        shift = (-self.mean * inv_std).detach().clone()
        const = float(0.5 * self.flow.dim * math.log(2 * math.pi) + self.std.log().sum())
        n, d = y.shape
        out = torch.empty(n, dtype=y.dtype, device=y.device)
        for lo in range(0, n, block):
            x = torch.addcmul(shift, y[lo:lo + block], inv_std)
            logdet = None
            for c in couplings:
                if c.perm is not None:
                    x = x.index_select(1, c.perm)
                x1, x2 = x[:, :c.split], x[:, c.split:]
                h = torch.addmm(c.b1, x1, c.w1).relu_()
                h = torch.addmm(c.b2, h, c.w2).relu_()
                st = torch.addmm(c.b3, h, c.w3)
                half = d - c.split
                s = st[:, :half].mul_(1.0 / c.clamp).tanh_().mul_(c.clamp)
                logdet = s.sum(dim=1) if logdet is None else logdet.add_(s.sum(dim=1))
                x2 = torch.addcmul(st[:, half:], x2, s.exp_())
                x = torch.cat([x1, x2], dim=1)
            nll = x.square().sum(dim=1).mul_(0.5).add_(const)
            out[lo:lo + block] = nll if logdet is None else nll.sub_(logdet)
        return out
