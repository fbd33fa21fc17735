"""Shapes and invariants of the networks (encoder, decoder, Real-NVP, Deep SVDD)."""

from __future__ import annotations

import math

import pytest
import torch

from anomalynav.models.anomaly import AnomalyModel, Architecture
from anomalynav.models.autoencoder import AutoEncoder, Decoder
from anomalynav.models.cells import feature_map_size
from anomalynav.models.encoder import Encoder
from anomalynav.models.flow import FlowHead, RealNVP
from anomalynav.models.svdd import SVDDHead


def _randomise_last_layers(flow: RealNVP, gen: torch.Generator) -> None:
    """Zero-initialised couplings are the identity; make them non-trivial for the tests."""
    with torch.no_grad():
        for coupling in flow.couplings:
            last = coupling.net[-1]
            last.weight.copy_(torch.randn(last.weight.shape, generator=gen) * 0.5)
            last.bias.copy_(torch.randn(last.bias.shape, generator=gen) * 0.5)


@pytest.mark.parametrize("channels", [1, 3, 7])
def test_encoder_decoder_patch_shapes(channels: int) -> None:
    x = torch.rand(5, channels, 32, 32)
    y = Encoder(channels)(x)
    assert y.shape == (5, 128, 1, 1)
    x_hat = Decoder(channels)(y)
    assert x_hat.shape == x.shape
    assert x_hat.abs().max() <= 1.0
    assert AutoEncoder(Encoder(channels), Decoder(channels)).loss(x).shape == (5,)


def test_decoder_forward_equals_its_layer_stack_values_and_gradients() -> None:
    torch.manual_seed(0)
    dec = Decoder(7)
    with torch.no_grad():
        for p in dec.parameters():
            p.mul_(3.0)  # out of tanh's linear range, so a wrong fold would show
    y = torch.randn(2, 128, 3, 4, requires_grad=True)
    fast, ref = dec(y), dec.net(y)
    assert fast.shape == ref.shape == (2, 7, 40, 44)
    torch.testing.assert_close(fast, ref, rtol=1e-4, atol=1e-4)
    (g_fast,) = torch.autograd.grad(fast.square().sum(), dec.net[5].weight)
    (g_ref,) = torch.autograd.grad(ref.square().sum(), dec.net[5].weight)
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-4, atol=1e-5 * float(g_ref.abs().max()))


def test_fully_convolutional_on_an_image() -> None:
    torch.manual_seed(0)
    enc, dec = Encoder(7), Decoder(7)
    image = torch.rand(1, 7, 480, 848)
    with torch.no_grad():
        y = enc(image)
        assert y.shape == (1, 128, 480 // 4 - 7, 848 // 4 - 7)
        assert y.shape[2:] == feature_map_size(480, 848)
        assert dec(y).shape == image.shape
        # Map cell (i, j) is the embedding of the 32x32 patch at pixel (4i, 4j).
        for i, j in [(0, 0), (3, 10), (100, 200)]:
            patch = image[:, :, 4 * i:4 * i + 32, 4 * j:4 * j + 32]
            torch.testing.assert_close(enc(patch)[0, :, 0, 0], y[0, :, i, j],
                                       rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("height", "width"), [(75, 93), (64, 64), (33, 36)])
def test_dense_encoder_at_a_cell_step_is_the_full_map_subsampled(height: int,
                                                                 width: int) -> None:
    torch.manual_seed(1)
    enc = Encoder(7)
    image = torch.rand(1, 7, height, width)
    with torch.no_grad():
        full = enc(image)
        torch.testing.assert_close(enc.dense(image), full, rtol=1e-5, atol=1e-6)
        for step in (2, 3):
            torch.testing.assert_close(enc.dense(image, step), full[:, :, ::step, ::step],
                                       rtol=1e-5, atol=1e-6)


def test_flow_is_invertible() -> None:
    gen = torch.Generator().manual_seed(0)
    flow = RealNVP(128, n_couplings=6).double()
    _randomise_last_layers(flow, gen)
    y = torch.randn(64, 128, generator=gen, dtype=torch.float64)
    z, logdet = flow(y)
    assert z.shape == y.shape and logdet.shape == (64,)
    assert not torch.allclose(z, y)
    torch.testing.assert_close(flow.inverse(z), y, rtol=1e-7, atol=1e-7)


def test_flow_logdet_equals_autograd_jacobian() -> None:
    gen = torch.Generator().manual_seed(1)
    flow = RealNVP(6, n_couplings=5, hidden=16).double()
    _randomise_last_layers(flow, gen)
    for y in torch.randn(4, 6, generator=gen, dtype=torch.float64):
        jac = torch.autograd.functional.jacobian(lambda v: flow(v[None])[0][0], y)
        _, logabsdet = torch.linalg.slogdet(jac)
        torch.testing.assert_close(flow(y[None])[1][0], logabsdet, rtol=1e-9, atol=1e-9)


def test_untrained_flow_is_standard_normal_and_scale_is_bounded() -> None:
    flow = RealNVP(8, n_couplings=4, hidden=16)
    y = torch.randn(10, 8)
    expected = torch.distributions.Normal(0.0, 1.0).log_prob(y).sum(dim=1)
    torch.testing.assert_close(flow.log_prob(y), expected)
    _randomise_last_layers(flow, torch.Generator().manual_seed(2))
    with torch.no_grad():
        for coupling in flow.couplings:
            coupling.net[-1].weight.mul_(1e3)
    _, logdet = flow(y * 100)
    assert logdet.abs().max() <= 4 * 4 * flow.couplings[0].scale_clamp + 1e-4


def test_flow_head_scores_per_vector_on_maps() -> None:
    head = FlowHead(16, n_couplings=3, hidden=32)
    _randomise_last_layers(head.flow, torch.Generator().manual_seed(3))
    fmap = torch.randn(2, 16, 3, 5) * 3 + 1
    head.set_standardisation(fmap.movedim(1, -1).reshape(-1, 16))
    nll_map = head.nll(fmap)
    assert nll_map.shape == (2, 3, 5)
    vectors = fmap.movedim(1, -1).reshape(-1, 16)
    torch.testing.assert_close(nll_map.reshape(-1), head.nll(vectors))
    # The standardisation's Jacobian is included: -log p of y, not of the standardised y.
    expected = -(head.flow.log_prob((vectors - head.mean) / head.std) - head.std.log().sum())
    torch.testing.assert_close(head.nll(vectors), expected)


def test_svdd_center_rule_and_soft_boundary() -> None:
    head = SVDDHead(5, soft=True, nu=0.1)
    y = torch.tensor([[0.05, -0.05, 0.0, 0.5, -0.3]]).repeat(4, 1)
    head.set_center(y)
    torch.testing.assert_close(head.center, torch.tensor([0.1, -0.1, 0.1, 0.5, -0.3]))
    dist = torch.arange(1.0, 11.0)
    head.update_radius(dist)
    assert math.isclose(float(head.radius), float(torch.quantile(dist.sqrt(), 0.9)),
                        rel_tol=1e-6)
    emb = torch.randn(7, 5)
    d = head.distance(emb)
    torch.testing.assert_close(d, ((emb - head.center) ** 2).sum(dim=1))
    torch.testing.assert_close(head.score(emb), d - head.radius ** 2)
    r2 = head.radius ** 2
    torch.testing.assert_close(head.loss(emb), r2 + torch.relu(d - r2) / 0.1)
    hard = SVDDHead(5, soft=False)
    hard.set_center(y)
    torch.testing.assert_close(hard.loss(emb), hard.distance(emb))
    torch.testing.assert_close(hard.score(emb), hard.distance(emb))


@pytest.mark.parametrize("head", ["ae", "svdd", "nvp"])
def test_model_score_maps(head: str) -> None:
    model = AnomalyModel(Architecture(4, head))  # type: ignore[arg-type]
    with torch.no_grad():
        assert model.score(torch.rand(3, 4, 32, 32)).shape == (3,)
        expected = (64, 96) if head == "ae" else feature_map_size(64, 96)
        assert model.score_map(torch.rand(2, 4, 64, 96)).shape == (2, *expected)
    rebuilt = AnomalyModel(Architecture.from_dict(model.architecture))
    assert rebuilt.state_dict().keys() == model.state_dict().keys()


def test_photometric_augmentation_touches_rgb_only_and_is_seeded() -> None:
    from anomalynav.models.augment import Photometric

    x = torch.rand(64, 7, 32, 32)
    aug = Photometric(gain=(0.2, 1.2), cast=0.1, noise=0.0)
    a = aug(x, torch.Generator().manual_seed(5))
    b = aug(x, torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a[:, 3:], x[:, 3:])              # geometry is not light
    assert float(a[:, :3].min()) >= 0.0 and float(a[:, :3].max()) <= 1.0
    # Without noise each patch's RGB is scaled by its own gain x cast: the ratio of its
    # unclipped means is within the ranges.
    ratio = a[:, :3].mean((2, 3)) / x[:, :3].mean((2, 3))
    assert float(ratio.min()) > 0.2 * 0.9 - 1e-4 and float(ratio.max()) < 1.2 * 1.1 + 1e-4
    assert float(ratio.std()) > 0.1                             # patches differ
    with pytest.raises(ValueError):
        Photometric(gain=(1.0, 0.5))


def test_preset_names_known_without_torch_match_the_presets() -> None:
    from anomalynav.models.methods import DEFAULT_PRESET, PRESET_NAMES
    from anomalynav.models.train import PRESETS

    assert set(PRESETS) == set(PRESET_NAMES) and DEFAULT_PRESET in PRESETS
    assert PRESETS["paper"].augment is None and PRESETS["fast"].augment is None
