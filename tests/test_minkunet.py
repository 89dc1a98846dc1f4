"""MinkUNet on m3net's sparse engine: structure, presets, norm injection, and one real scan."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import m3net
from m3net.models.minkunet import MINKUNET_PRESETS, MinkUNet, count_parameters
from m3net.sparse import SparseBatchNorm, SparseTensor, use_backend
from conftest import realdata_path

SMALL = dict(channels=(8, 8, 16, 16, 16, 16, 8, 8), layers=(1, 1, 1, 1, 1, 1, 1, 1), base_channels=8)


def _spunet_parameter_count(in_channels=4, channels=(32, 64, 128, 256, 256, 128, 96, 96),
                            layers=(2, 3, 4, 6, 2, 2, 2, 2), base=32, stem_kernel=5) -> int:
    """Parameters of Pointcept's SpUNet-v1m1 (bias-free convs + BN affine), counted from its spec."""
    def conv(cin, cout, k):
        return k**3 * cin * cout

    def bn(c):
        return 2 * c

    def block(cin, cout):
        proj = 0 if cin == cout else conv(cin, cout, 1) + bn(cout)
        return conv(cin, cout, 3) + bn(cout) + conv(cout, cout, 3) + bn(cout) + proj

    stages = len(channels) // 2
    total = conv(in_channels, base, stem_kernel) + bn(base)
    skips, c = [base], base
    for s in range(stages):
        total += conv(c, channels[s], 2) + bn(channels[s])
        total += block(channels[s], channels[s]) * layers[s]
        c = channels[s]
        skips.append(c)
    for i in range(stages):
        out = channels[stages + i]
        total += conv(c, out, 2) + bn(out)
        total += block(out + skips[stages - 1 - i], out) + block(out, out) * (layers[stages + i] - 1)
        c = out
    return total


def _random_batch(num_samples=2, points=600, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = (torch.rand(num_samples * points, 4, generator=g) - 0.5) * torch.tensor([6.0, 6.0, 2.0, 1.0])
    batch = torch.arange(num_samples).repeat_interleave(points)
    coords, p2v, _ = m3net.ops.voxelize(pts, batch, 0.1)
    return coords, m3net.ops.pool_to_voxels(pts, p2v, len(coords), "mean")


@pytest.mark.parametrize("preset", sorted(MINKUNET_PRESETS))
def test_parameter_count_matches_spec(preset):
    model = MinkUNet.from_preset(preset)
    count = count_parameters(model)
    print(f"MinkUNet[{preset}]: {count:,} parameters")
    assert count == _spunet_parameter_count(channels=MINKUNET_PRESETS[preset]["channels"])
    assert model.out_channels == MINKUNET_PRESETS[preset]["channels"][-1]


def test_forward_shapes_and_strides():
    coords, feats = _random_batch()
    model = MinkUNet(in_channels=4, **SMALL)
    out = model(SparseTensor(coords, feats))
    assert out.stride == 1 and out.coords is coords and out.feats.shape == (len(coords), 8)
    strides = sorted(out.cache.coords)
    assert strides == [1, 2, 4, 8, 16]


def test_matches_reference_backend_float64():
    coords, feats = _random_batch()
    model = MinkUNet(in_channels=4, **SMALL).double()
    feats = feats.double()
    out = model(SparseTensor(coords, feats)).feats
    grads = torch.autograd.grad(out.square().sum(), list(model.parameters()))
    with use_backend("reference"):
        expected = model(SparseTensor(coords, feats)).feats
        expected_grads = torch.autograd.grad(expected.square().sum(), list(model.parameters()))
    torch.testing.assert_close(out, expected)
    for g, e in zip(grads, expected_grads):
        torch.testing.assert_close(g, e)


def test_norm_layer_injection_sees_voxel_domains():
    seen = []

    class RecordingNorm(nn.Module):
        def __init__(self, channels):
            super().__init__()
            self.bn = SparseBatchNorm(channels)

        def forward(self, x):
            seen.append(x.voxel_domain)
            return self.bn(x)

    coords, feats = _random_batch()
    model = MinkUNet(in_channels=4, norm_layer=RecordingNorm, **SMALL)
    model(SparseTensor(coords, feats, sample_domain=torch.tensor([0, 2])))
    assert seen and all(set(d.unique().tolist()) <= {0, 2} for d in seen)
    assert set(seen[-1].unique().tolist()) == {0, 2}


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="even length"):
        MinkUNet(channels=(32, 64, 128), layers=(1, 1, 1))
    with pytest.raises(ValueError, match="preset"):
        MinkUNet.from_preset("nope")


def test_real_scan_forward_backward_cpu():
    """The release's MinkUNet on the real SemanticKITTI scan voxelized at 0.05 m, on the CPU."""
    raw = np.fromfile(realdata_path("spvnas/assets/000000.bin"), dtype=np.float32).reshape(-1, 4)
    points = torch.from_numpy(raw)
    coords, point2voxel, _ = m3net.ops.voxelize(points, voxel_size=0.05)
    feats = m3net.ops.pool_to_voxels(points, point2voxel, len(coords), "mean")
    torch.manual_seed(0)
    model = MinkUNet()  # in_channels=4, stem 5, (32, 64, 128, 256, 256, 128, 96, 96), (2, 3, 4, 6, 2, 2, 2, 2)
    head = nn.Linear(model.out_channels, 19)
    out = model(SparseTensor(coords, feats))
    assert out.feats.shape == (len(coords), 96) and torch.isfinite(out.feats).all()
    labels = torch.randint(0, 19, (len(coords),))
    loss = nn.functional.cross_entropy(head(m3net.ops.unpool_to_points(out.feats, point2voxel)), labels[point2voxel])
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert model.stem[0].weight.grad.abs().sum() > 0 and model.dec[-1][-1].conv2.weight.grad.abs().sum() > 0
