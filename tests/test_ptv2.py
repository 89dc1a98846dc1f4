"""PTv2 backbone: grouped vector attention vs a per-neighbour loop, parameter count vs Pointcept's
layer list, forward/backward on a real scan, decoupled norms and sample isolation, config build,
and a 2-iteration training run of the ptv2 preset."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

import m3net
from m3net.config import load_config
from m3net.models import DecoupledBatchNorm, build_model, decoupled_norm_layer
from m3net.models.ptv2 import (
    PTV2_PRESETS,
    GroupedVectorAttention,
    PointTransformerV2,
    count_parameters,
    layer_shapes,
)
from m3net.models.ptv2 import Neighbourhood
from m3net.sparse import SparseTensor
from conftest import (CUDA, assert_same_training_step, randomise_norm_statistics, realdata_path,
                      train_preset_two_iterations, training_step_record)

ops = m3net.ops


def _gva_loop(attn: GroupedVectorAttention, feats, positions, index, domain):
    """Grouped vector attention written out per point and per neighbour (eval-mode norms)."""
    def lnr(layer, x, d):  # LinearNormReLU on one row of dataset d
        return F.relu(layer.norm(layer.linear(x)[None], domain=torch.tensor([d]))[0])

    def pe(mlp, p, d):
        return mlp.out(lnr(mlp.hidden, p, d))

    c, groups = attn.channels, attn.groups
    out = torch.zeros_like(feats)
    for i in range(feats.shape[0]):
        d = int(domain[i])
        q = lnr(attn.query, feats[i], d)
        weights, values = [], []
        for j in index[i].tolist():
            if j < 0:
                continue
            rel = positions[j] - positions[i]
            r = lnr(attn.key, feats[j], int(domain[j])) - q
            v = attn.value(feats[j])
            if attn.pe_multiplier is not None:
                r = r * pe(attn.pe_multiplier, rel, d)
            if attn.pe_bias is not None:
                b = pe(attn.pe_bias, rel, d)
                r, v = r + b, v + b
            weights.append(attn.weight_out(lnr(attn.weight_hidden, r, d)))
            values.append(v)
        w = torch.stack(weights).softmax(dim=0)  # [valid, G]
        v = torch.stack(values).view(len(values), groups, c // groups)
        out[i] = (w.unsqueeze(-1) * v).sum(0).reshape(c)
    return out


@pytest.mark.parametrize("pe_multiplier, pe_bias", [(True, True), (False, True), (True, False)])
def test_gva_matches_per_neighbour_loop(pe_multiplier, pe_bias):
    torch.manual_seed(0)
    n, c, groups, k = 30, 12, 3, 6
    positions = torch.rand(n, 3, dtype=torch.float64) * 2
    batch = torch.tensor([0] * 26 + [1] * 4)  # sample 1 has fewer than k points: padded neighbours
    domain = torch.tensor([0] * 26 + [1] * 4)
    feats = torch.randn(n, c, dtype=torch.float64)
    norm_layer = decoupled_norm_layer(2)
    attn = GroupedVectorAttention(c, groups, norm_layer, pe_multiplier=pe_multiplier, pe_bias=pe_bias).double()
    randomise_norm_statistics(attn)
    attn.eval()
    index = ops.knn_query(positions, batch, k).index
    assert (index[26:] == -1).any()
    nbrs = Neighbourhood(index, index >= 0, ops.relative_positions(positions, index))
    with torch.no_grad():
        fast = attn(feats, nbrs, domain)
        slow = _gva_loop(attn, feats, positions, index, domain)
    torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-10)


# ---- parameter count, derived independently from Pointcept's PT-v2m2 layer list -----------------


def _pointcept_count(cfg: dict, in_channels: int) -> int:
    """Parameters of Pointcept's PointTransformerV2 backbone (no seg head), plain BatchNorm (2C each),
    written from its module definitions: Linear(a, b) = a*b (+ b bias)."""
    def lnr(a, b, bias):  # Linear + BatchNorm (+ ReLU)
        return a * b + (b if bias else 0) + 2 * b

    def gva(c, g):
        pe = lnr(3, c, True) + c * c + c
        return (2 * lnr(c, c, cfg.get("qkv_bias", True)) + c * c + c + pe * cfg["pe_multiplier"] + pe * cfg["pe_bias"]
                + lnr(c, g, True) + g * g + g)

    def block(c, g):  # fc1 + norm1, attn, norm2, fc3 + norm3
        return c * c + 2 * c + gva(c, g) + 2 * c + c * c + 2 * c

    c0 = cfg["patch_embed_channels"]
    total = lnr(in_channels, c0, False) + cfg["patch_embed_depth"] * block(c0, cfg["patch_embed_groups"])
    widths = [c0, *cfg["enc_channels"]]
    up = [*cfg["dec_channels"], widths[-1]]
    for i in range(len(cfg["enc_channels"])):
        total += lnr(widths[i], widths[i + 1], False) + cfg["enc_depths"][i] * block(widths[i + 1], cfg["enc_groups"][i])
        dc = cfg["dec_channels"][i]
        total += lnr(up[i + 1], dc, True) + lnr(widths[i], dc, True) + cfg["dec_depths"][i] * block(dc, cfg["dec_groups"][i])
    return total


@pytest.mark.parametrize("preset", sorted(PTV2_PRESETS))
def test_parameter_count_matches_pointcept_layer_list(preset):
    model = PointTransformerV2.from_preset(preset, in_channels=4)
    assert count_parameters(model) == _pointcept_count(PTV2_PRESETS[preset], 4)
    shapes = layer_shapes(model)
    cfg = PTV2_PRESETS[preset]
    assert shapes[0] == ("patch_embed", cfg["patch_embed_channels"], cfg["patch_embed_groups"], 8)
    assert [s[1] for s in shapes[1:5]] == list(cfg["enc_channels"])
    assert [s[1] for s in shapes[5:]] == list(cfg["dec_channels"])
    assert model.out_channels == cfg["dec_channels"][0]


def test_m3net_paper_preset_is_the_papers_widths():
    cfg = PTV2_PRESETS["m3net_paper"]
    assert [cfg["patch_embed_channels"], *cfg["enc_channels"]] == [32, 64, 128, 256, 512]
    assert list(cfg["dec_channels"]) == [64, 64, 128, 256]
    assert cfg["pe_multiplier"] is True
    # base.yaml's ptv2 block is this preset (one fact, two places that must agree).
    base = load_config("base").model.backbone.ptv2
    for key, value in cfg.items():
        assert (list(base[key]) if isinstance(value, tuple) else base[key]) == (list(value) if isinstance(value, tuple) else value), key


# ---- the full backbone on a real scan -------------------------------------------------------------


def _real_scan_tensor(device="cpu", voxel=0.4, half_extent=10.0, copies=1):
    raw = np.fromfile(realdata_path("spvnas/assets/000000.bin"), dtype=np.float32).reshape(-1, 4)
    pts = torch.from_numpy(raw)
    pts = pts[(pts[:, :2].abs() < half_extent).all(1)]
    clouds = [pts] + [pts * torch.tensor([-1.0, 1.0, 1.0, 1.0]) for _ in range(copies - 1)]
    points = torch.cat(clouds).to(device)
    batch = torch.cat([torch.full((len(c),), b, dtype=torch.long) for b, c in enumerate(clouds)]).to(device)
    coords, p2v, _ = ops.voxelize(points, batch, voxel)
    feats = ops.pool_to_voxels(points, p2v, coords.shape[0], "mean")
    voxel_size = torch.full((copies, 3), voxel, dtype=torch.float64, device=device)
    return coords, feats, voxel_size


def _coarse_ptv2(**kwargs):
    """The paper's PTv2+ with grid sizes x4 (the input is voxelised at 0.4 m instead of 0.05 m)."""
    grid = [g * 4 for g in PTV2_PRESETS["m3net_paper"]["grid_sizes"]]
    return PointTransformerV2.from_preset("m3net_paper", grid_sizes=grid, **kwargs)


def _narrow_ptv2(**kwargs):
    """All stages and blocks of the paper's PTv2+ at a quarter of its widths (same groups of 8 -> 2..16)."""
    narrow = dict(patch_embed_channels=8, patch_embed_groups=2, enc_channels=(16, 32, 64, 128), enc_groups=(2, 4, 8, 16),
                  dec_channels=(16, 16, 32, 64), dec_groups=(2, 2, 4, 8))
    return _coarse_ptv2(**narrow, **kwargs)


def test_forward_backward_on_real_scan(device):
    torch.manual_seed(0)
    coords, feats, voxel_size = _real_scan_tensor(device)
    model = _coarse_ptv2().to(device)
    out = model(SparseTensor(coords, feats, voxel_size=voxel_size))
    assert out.feats.shape == (coords.shape[0], 64) and torch.equal(out.coords, coords)
    assert torch.isfinite(out.feats).all()
    out.feats.square().mean().backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, f"no/non-finite gradient for {missing[:5]}"
    assert all(float(p.grad.abs().sum()) > 0 for name, p in model.named_parameters() if name.endswith("linear.weight"))


def test_checkpointed_blocks_give_the_same_step():
    """Activation checkpointing changes what backward keeps, not the numbers: same output, same
    gradients, and running statistics updated once (the recomputation leaves them alone)."""
    coords, feats, voxel_size = _real_scan_tensor(voxel=0.6, half_extent=8.0, copies=2)
    results = []
    for checkpoint in (False, True):
        torch.manual_seed(0)
        model = _narrow_ptv2(norm_layer=decoupled_norm_layer(2, sync=False), drop_path=0.2,
                             checkpoint=checkpoint).double().train()
        torch.manual_seed(1)  # same stochastic-depth masks in both runs
        out = model(SparseTensor(coords, feats.double(), sample_domain=torch.tensor([0, 1]), voxel_size=voxel_size)).feats
        out.square().mean().backward()
        results.append(training_step_record(model, out))
    assert_same_training_step(*results)


def test_samples_do_not_interact_and_decoupled_norms_route_per_dataset():
    """Eval mode: a sample's output is the same alone or in a mixed-dataset batch (kNN and grid
    pooling stay inside a sample); the dataset id selects the norm statistics."""
    torch.manual_seed(0)
    coords, feats, voxel_size = _real_scan_tensor(voxel=0.6, half_extent=8.0, copies=2)
    model = _narrow_ptv2(norm_layer=decoupled_norm_layer(2)).eval()
    randomise_norm_statistics(model)
    with torch.no_grad():
        mixed = model(SparseTensor(coords, feats, sample_domain=torch.tensor([0, 1]), voxel_size=voxel_size)).feats
        first = coords[:, 0] == 0
        alone = model(SparseTensor(coords[first], feats[first], sample_domain=torch.tensor([0]),
                                   voxel_size=voxel_size[:1])).feats
        other_domain = model(SparseTensor(coords[first], feats[first], sample_domain=torch.tensor([1]),
                                          voxel_size=voxel_size[:1])).feats
    torch.testing.assert_close(mixed[first], alone, rtol=1e-4, atol=1e-4)
    assert (other_domain - alone).abs().max() > 1e-2
    # Every norm routes by dataset: swapping the two datasets' statistics swaps the outputs.
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, DecoupledBatchNorm):
                for t in (m.weight, m.bias, m.running_mean, m.running_var):
                    t.copy_(t.flip(0))
        swapped = model(SparseTensor(coords[first], feats[first], sample_domain=torch.tensor([0]),
                                     voxel_size=voxel_size[:1])).feats
    torch.testing.assert_close(swapped, other_domain, rtol=1e-5, atol=1e-5)


def test_input_errors():
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0]], dtype=torch.int32)
    model = PointTransformerV2.from_preset("m3net_paper")
    with pytest.raises(ValueError, match="voxel_size"):
        model(SparseTensor(coords, torch.randn(2, 4)))
    with pytest.raises(ValueError, match="stride-1"):
        model(SparseTensor(coords, torch.randn(2, 4), stride=2, voxel_size=torch.ones(1, 3)))
    with pytest.raises(ValueError, match="enc_groups has 3 entries"):
        PointTransformerV2(enc_groups=(8, 16, 32))
    with pytest.raises(ValueError, match="do not split into"):
        PointTransformerV2(patch_embed_channels=30, patch_embed_groups=4)
    with pytest.raises(ValueError, match="grid sizes must be positive"):
        PointTransformerV2(grid_sizes=(0.1, 0.0, 0.4, 0.8))


@CUDA
def test_cpu_cuda_agree_in_eval_mode():
    coords, feats, voxel_size = _real_scan_tensor()
    model = _coarse_ptv2().eval()
    randomise_norm_statistics(model)
    with torch.no_grad():
        cpu = model(SparseTensor(coords, feats, voxel_size=voxel_size)).feats
        gpu = model.cuda()(SparseTensor(coords.cuda(), feats.cuda(), voxel_size=voxel_size.cuda())).feats
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-3, atol=1e-3)


@CUDA
def test_amp_training_step_on_cuda():
    coords, feats, voxel_size = _real_scan_tensor("cuda", voxel=0.1, half_extent=20.0, copies=2)
    model = PointTransformerV2.from_preset("m3net_paper").cuda()
    with torch.autocast("cuda", dtype=torch.float16):
        out = model(SparseTensor(coords, feats, voxel_size=voxel_size))
        loss = out.feats.float().square().mean()
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in model.parameters())


# ---- config and training ---------------------------------------------------------------------------


def test_build_model_from_config():
    cfg = load_config("m3net-data-ptv2")
    model = build_model(cfg.model, torch.ones(3, 5, dtype=torch.bool))
    assert isinstance(model.backbone, PointTransformerV2)
    assert model.backbone.out_channels == 64 and model.head[-1].in_features == 64
    assert model.backbone.patch_proj.norm.norm.num_domains == 3  # decoupled BN, one set per dataset
    # model.backbone.ptv2's keys are the constructor's arguments, as written
    tiny = build_model(load_config("m3net-data-ptv2", list(TINY_PTV2)).model, torch.ones(3, 5, dtype=torch.bool))
    assert tiny.backbone.out_channels == 8 and tiny.head[-1].in_features == 8
    for preset in ("single-semantickitti-ptv2", "single-nuscenes-ptv2", "single-waymo-ptv2"):
        cfg = load_config(preset)
        assert cfg.model.backbone.name == "ptv2" and len(cfg.data.datasets) == 1


TINY_PTV2 = (
    "model.backbone.ptv2.patch_embed_channels=8",
    "model.backbone.ptv2.patch_embed_groups=2",
    "model.backbone.ptv2.enc_channels=[8, 8, 8, 8]",
    "model.backbone.ptv2.enc_groups=[2, 2, 2, 2]",
    "model.backbone.ptv2.enc_depths=[1, 1, 1, 1]",
    "model.backbone.ptv2.dec_channels=[8, 8, 8, 8]",
    "model.backbone.ptv2.dec_groups=[2, 2, 2, 2]",
    "model.backbone.ptv2.grid_sizes=[1.0, 2.0, 4.0, 8.0]",
)


def test_two_iteration_training_of_the_ptv2_preset(tmp_path_factory, tmp_path):
    changed = train_preset_two_iterations("m3net-data-ptv2", tmp_path_factory.mktemp("synthetic"), tmp_path, TINY_PTV2,
                                          PointTransformerV2)
    assert any("attn" in k for k in changed) and any("down" in k for k in changed)
