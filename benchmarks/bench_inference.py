"""Dense inference speed at 848x480, RGB+G+N, on this CPU: the paper's Table III.

Times ``Detector.score_image`` (the whole dense pass: network, upsampling to pixels) for
``ae``, ``svdd-hard`` and ``nvp-fixed`` with the paper's architecture (weights do not
change the speed; random ones are used), measures a large float32 matrix product in the
same run, counts each model's multiply-adds analytically and prints the achieved GFLOP/s
as a share of the matrix-product figure. For Real-NVP it also times a straightforward
implementation of the dense pass whose coupling split uses masked 1x1 convolutions, as
the authors' public code does (``networks/real_nvp.py``: the conditioning and changed
halves are cut out of the full-width map by 1x1 convolutions with 0/1 selection weights and
written back by another), in NCHW under ``torch.no_grad`` like that code, and the same
masked flow on our channels-last encoder (isolating the coupling split). Both compute the
same function as ours (checked).

FLOPs are 2 x multiply-adds of the convolutions and matrix products actually executed
(element-wise work is not counted): the ae decodes every cell on its own (see
``Decoder.cell_errors`` in anomalynav.models.autoencoder), the paper-style full-image decode
is timed for reference.

    .venv/bin/python benchmarks/bench_inference.py [--reps 7] [--threads N] [--compile]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from anomalynav.data.modalities import ModalitySet, Preprocessing
from anomalynav.models.anomaly import AnomalyModel, Architecture
from anomalynav.models.cells import feature_map_size
from anomalynav.models.detector import Detector, FittedState
from anomalynav.models.flow import FLOW_BLOCK
from anomalynav.models.methods import METHODS

MODS = ModalitySet.parse("RGB+G+N")


def timed(fn: Callable[[], object], reps: int, warmup: int = 2) -> tuple[float, float]:
    """(median, min) seconds of ``reps`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts)


def matmul_gflops(n: int = 2048, reps: int = 7) -> float:
    """Best float32 n x n x n matrix-product speed in GFLOP/s."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    out = torch.empty(n, n)
    _, best = timed(lambda: torch.mm(a, b, out=out), reps)
    return 2 * n**3 / best / 1e9


# --------------------------------------------------------------------------------------------
# FLOP counts (multiply-adds x 2)
# --------------------------------------------------------------------------------------------

def encoder_flops(c: int, height: int, width: int) -> float:
    """Encoder: 5x5 convs c->32->64->128 (two max-pools), 1x1 128->128."""
    total = 0.0
    h, w = height, width
    for cin, cout, k, pool in ((c, 32, 5, True), (32, 64, 5, True), (64, 128, 5, False),
                               (128, 128, 1, False)):
        h, w = h - k + 1, w - k + 1
        total += 2.0 * cin * cout * k * k * h * w
        if pool:
            h, w = h // 2, w // 2
    return total


def flow_flops(n: int, couplings: int, dim: int = 128, hidden: int = 256) -> float:
    half = dim // 2
    return 2.0 * n * couplings * (half * hidden + hidden * hidden + hidden * dim)


def masked_flow_flops(n: int, couplings: int, dim: int = 128, hidden: int = 256) -> float:
    """Ours plus the two selection convs (dim -> dim/2 each) and the write-back (dim/2 -> dim)."""
    half = dim // 2
    return flow_flops(n, couplings, dim, hidden) + 2.0 * n * couplings * 3 * dim * half


def ae_cell_flops(n: int, c: int) -> float:
    """Per-cell decode: 128->128, 128->64x5x5, fused stride-2 6x6 ConvT (5->14), sub-pixel
    3x3 conv 32->4c on the padded 18x18 map (-> 16x16 x 4 phases = 32x32)."""
    per = 128 * 128 + 128 * 64 * 25 + 5 * 5 * 64 * 32 * 36 + 16 * 16 * 4 * c * 32 * 9
    return 2.0 * n * per


def ae_full_decode_flops(c: int, height: int, width: int) -> float:
    """Paper-style decode of the whole map (not patch-consistent, for reference)."""
    h, w = feature_map_size(height, width)
    f = 2.0 * h * w * (128 * 128 + 128 * 64 * 25)
    h, w = 2 * (h + 4), 2 * (w + 4)
    f += 2.0 * h * w * 64 * 32 * 25
    h, w = 2 * (h + 4), 2 * (w + 4)
    f += 2.0 * h * w * 32 * c * 25
    return f


# --------------------------------------------------------------------------------------------
# The straightforward masked-convolution Real-NVP
# --------------------------------------------------------------------------------------------

class MaskedConvFlow(nn.Module):
    """Real-NVP on a (B, D, h, w) map with the coupling split done by 1x1 convolutions.

    As the authors' ``RealNVPBlock``: ``x_fix = conv1x1(x, S_fix)``, ``x_change =
    conv1x1(x, S_change)`` (0/1 selection weights, D -> D/2), scale and shift from 1x1 convs
    (D/2 -> 256 -> 256 -> D), ``x = x * keep + conv1x1(x_change * exp(s) + t, S_change^T)``.
    The map stays in the original feature order; our fixed permutations become the
    selection matrices, so it computes exactly ``FlowHead.nll``.
    """

    def __init__(self, model: AnomalyModel) -> None:
        super().__init__()
        head = model.flow
        assert head is not None
        d = head.flow.dim
        order = torch.arange(d)
        self.fix, self.change, self.keep, self.nets, self.clamps = [], [], [], nn.ModuleList(), []
        for c in head.flow.couplings:
            order = order[c.perm]
            s = c.split
            sel = torch.zeros(d, d)
            sel[torch.arange(d), order] = 1.0  # row r picks original feature order[r]
            self.fix.append(sel[:s, :, None, None].clone())
            self.change.append(sel[s:, :, None, None].clone())
            keep = torch.zeros(1, d, 1, 1)
            keep[0, order[:s]] = 1.0
            self.keep.append(keep)
            net = nn.Sequential(nn.Conv2d(s, 256, 1), nn.ReLU(), nn.Conv2d(256, 256, 1),
                                nn.ReLU(), nn.Conv2d(256, 2 * (d - s), 1))
            for conv, lin in zip(net[::2], c.net[::2], strict=True):
                conv.weight.data.copy_(lin.weight.data[:, :, None, None])
                conv.bias.data.copy_(lin.bias.data)
            self.nets.append(net)
            self.clamps.append(float(c.scale_clamp))
        self.register_buffer("mean", head.mean.view(1, -1, 1, 1).clone())
        self.register_buffer("std", head.std.view(1, -1, 1, 1).clone())
        self.dim = d

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        """(B, D, h, w) embeddings -> (B, h, w) -log p."""
        x = (y - self.mean) / self.std
        logdet = torch.zeros_like(x[:, 0])
        for fix, change, keep, net, clamp in zip(self.fix, self.change, self.keep, self.nets,
                                                 self.clamps, strict=True):
            x_fix = F.conv2d(x, fix)
            x_change = F.conv2d(x, change)
            s, t = net(x_fix).chunk(2, dim=1)
            s = clamp * torch.tanh(s / clamp)
            x_change = x_change * s.exp() + t
            x = x * keep + F.conv2d(x_change, change.transpose(0, 1))
            logdet = logdet + s.sum(dim=1)
        log_p = (-0.5 * (x.square().sum(dim=1) + self.dim * math.log(2 * math.pi))
                 + logdet - self.std.log().sum())
        return -log_p


# --------------------------------------------------------------------------------------------

def random_model(head: str, seed: int = 0) -> AnomalyModel:
    torch.manual_seed(seed)
    m = AnomalyModel(Architecture(MODS.n_channels, head))
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.02)
        if m.flow is not None:
            m.flow.std.uniform_(0.5, 2.0)
    return m.eval()


def wrap(model: AnomalyModel, method: str) -> Detector:
    return Detector.from_fitted(FittedState(model, METHODS[method], Preprocessing(MODS), 0.0),
                                device="cpu")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=848)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--skip-ae", action="store_true", help="skip the (slow) autoencoder")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    H, W = args.height, args.width
    h, w = feature_map_size(H, W)
    n = h * w
    rng = np.random.default_rng(0)
    stack = rng.uniform(0, 1, (MODS.n_channels, H, W)).astype(np.float32)
    x_cl = torch.from_numpy(stack[None]).contiguous(memory_format=torch.channels_last)
    x_nchw = torch.from_numpy(stack[None]).contiguous()
    print(f"{W}x{H} {MODS} ({MODS.n_channels} channels) -> {h}x{w} = {n} cells; torch "
          f"{torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores; "
          f"load average {os.getloadavg()[0]:.1f}")
    mm_before = matmul_gflops(reps=args.reps)

    enc = encoder_flops(MODS.n_channels, H, W)
    rows: list[tuple[str, float, float, float]] = []   # name, median s, min s, flops
    models = {"nvp": random_model("nvp"), "svdd": random_model("svdd")}
    if not args.skip_ae:
        models["ae"] = random_model("ae")
    flops = {"nvp": enc + flow_flops(n, 6), "svdd": enc,
             "ae": enc + ae_cell_flops(n, MODS.n_channels)}
    names = {"nvp": "nvp-fixed", "svdd": "svdd-hard", "ae": "ae"}
    for key, model in models.items():
        det = wrap(model, names[key])
        med, best = timed(lambda det=det: det.score_image(stack), args.reps)
        rows.append((f"{names[key]} score_image", med, best, flops[key]))

    nvp = models["nvp"]
    with torch.inference_mode():
        y_cl = nvp.encoder.dense(x_cl)
        vec = y_cl.permute(0, 2, 3, 1).reshape(-1, 128)
        med, best = timed(lambda: nvp.encoder.dense(x_cl), args.reps)
        rows.append(("  encoder (channels-last, pool->lrelu)", med, best, enc))
        med, best = timed(lambda: nvp.flow.nll_rows(vec), args.reps)
        rows.append((f"  flow: (N,128) GEMM chain, blocks of {FLOW_BLOCK}", med, best,
                     flow_flops(n, 6)))
        med, best = timed(lambda: nvp.score_cells(x_cl), args.reps)
        rows.append(("  nvp cells only (no upsampling)", med, best, flops["nvp"]))
        fast_cells = nvp.score_cells(x_cl)[0]

    masked = MaskedConvFlow(nvp).eval()
    nvp_nchw = random_model("nvp")               # same weights (same seed), default layout
    with torch.no_grad():
        def straightforward() -> torch.Tensor:
            return masked(nvp_nchw.encoder(x_nchw))
        ref = straightforward()[0]
        err = float((ref - fast_cells).abs().max() / fast_cells.abs().max())
        med_sf, best_sf = timed(straightforward, args.reps)
        rows.append(("nvp masked-conv, straightforward (NCHW, no_grad)", med_sf, best_sf,
                     enc + masked_flow_flops(n, 6)))
    with torch.inference_mode():
        y_cl = nvp.encoder.dense(x_cl)
        med_mf, best_mf = timed(lambda: masked(y_cl), args.reps)
        rows.append(("  masked-conv flow only (channels-last map)", med_mf, best_mf,
                     masked_flow_flops(n, 6)))
        med_mc, best_mc = timed(lambda: masked(nvp.encoder.dense(x_cl)), args.reps)
        rows.append(("nvp masked-conv on our encoder (inference_mode)", med_mc, best_mc,
                     enc + masked_flow_flops(n, 6)))
        if "ae" in models:
            ae = models["ae"]
            med, best = timed(lambda: ae.score_map(x_cl), max(3, args.reps // 2))
            rows.append(("ae full-image decode (paper-style, not per patch)", med, best,
                         enc + ae_full_decode_flops(MODS.n_channels, H, W)))
    mm_after = matmul_gflops(reps=args.reps)
    mm = max(mm_before, mm_after)

    print(f"matrix product 2048^3 float32: {mm_before:.1f} GFLOP/s before, {mm_after:.1f} "
          f"after; shares below are of {mm:.1f}")
    print(f"{'':52s} {'ms (med)':>9s} {'ms (min)':>9s} {'Hz':>6s} {'GFLOP':>7s} "
          f"{'GFLOP/s':>8s} {'share':>6s}")
    for name, med, best, fl in rows:
        gf = fl / best / 1e9
        print(f"{name:52s} {med * 1e3:9.1f} {best * 1e3:9.1f} {1 / med:6.2f} {fl / 1e9:7.1f} "
              f"{gf:8.1f} {100 * gf / mm:5.1f}%")
    ours = next(r for r in rows if r[0] == "nvp-fixed score_image")
    print(f"masked-conv outputs equal ours to {err:.1e} (relative)")
    print(f"speed-up of dense nvp (score_image) over the straightforward masked-conv pass: "
          f"{med_sf / ours[1]:.2f}x median, {best_sf / ours[2]:.2f}x best; over the masked "
          f"flow on our encoder: {med_mc / ours[1]:.2f}x median")


if __name__ == "__main__":
    main()
