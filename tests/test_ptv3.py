"""PTv3 backbone: serialized patch attention vs a per-voxel softmax loop, forward/backward on a real
scan, sample isolation and per-dataset norms, order shuffling, config build, and 2-iteration
training runs of the ptv3 presets."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import m3net
from m3net.config import load_config
from m3net.models import DecoupledBatchNorm, build_model, decoupled_norm_layer
from m3net.models.ptv3 import PTV3_PRESETS, LevelSerialization, PointTransformerV3, SerializedAttention
from m3net.sparse import SparseTensor
from conftest import (CUDA, assert_same_training_step, randomise_norm_statistics, realdata_path,
                      train_preset_two_iterations, training_step_record)

ops = m3net.ops


def _small_level(counts=(37, 5, 0, 20), side=12, seed=0):
    """Unique random voxels of several samples (one empty, one smaller than the patch)."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for b, n in enumerate(counts):
        cells = torch.randperm(side**3, generator=g)[:n]
        xyz = torch.stack([cells // (side * side), (cells // side) % side, cells % side], 1) - side // 2
        rows.append(torch.cat([torch.full((n, 1), b), xyz], 1))
    return torch.cat(rows).to(torch.int32)


def _attention_loop(attn: SerializedAttention, feats, level: LevelSerialization, block_index: int, k: int):
    """Softmax attention written out per voxel over the voxels that share its patch (no padding,
    no SDPA): the patch of voxel i is the run of k consecutive voxels of its sample in curve order
    (the last run of a sample that does not fill a patch borrows the previous run's tail)."""
    c, h = attn.channels, attn.heads
    d = c // h
    qkv = attn.qkv(feats)
    q, key, v = qkv.view(-1, 3, h, d).unbind(1)
    o = level.order_perm[block_index % len(level.order_perm)]
    order = level.order[o].tolist()
    out = torch.zeros(feats.shape[0], c, dtype=feats.dtype)
    offsets = level.offsets.tolist()
    for b in range(len(offsets) - 1):
        seq = order[offsets[b]:offsets[b + 1]]
        n = len(seq)
        for pos, row in enumerate(seq):
            if n <= k:
                members = seq
            else:
                start = (pos // k) * k
                members = seq[start:start + k] if start + k <= n else seq[n - k:]
            m = torch.tensor(members)
            for head in range(h):
                logits = (key[m, head] @ q[row, head]) / math.sqrt(d)
                out[row, head * d:(head + 1) * d] = logits.softmax(0) @ v[m, head]
    return attn.proj(out)


@pytest.mark.parametrize("k", [8, 16])
def test_serialized_attention_matches_per_voxel_loop(k):
    torch.manual_seed(0)
    coords = _small_level()
    x = SparseTensor(coords, torch.randn(coords.shape[0], 12, dtype=torch.float64), batch_size=4)
    attn = SerializedAttention(12, heads=3).double()
    level = LevelSerialization.build(x, ("z", "hilbert", "hilbert-trans"), shuffle=False)
    for j in range(3):
        patches = level.for_block(j, k)
        assert patches.key_mask is not None  # sample 1 has 5 < k voxels
        expected = _attention_loop(attn, x.feats, level, j, k)
        torch.testing.assert_close(attn(x.feats, patches), expected, rtol=1e-10, atol=1e-10)


def test_patches_shrink_to_the_largest_sample_without_changing_the_attention():
    torch.manual_seed(0)
    coords = _small_level(counts=(9, 5, 0))
    x = SparseTensor(coords, torch.randn(coords.shape[0], 4, dtype=torch.float64), batch_size=3)
    attn = SerializedAttention(4, heads=2).double()
    level = LevelSerialization.build(x, ("hilbert",), shuffle=False)
    patches = level.for_block(0, 64)
    assert patches.patch_size == 9 and patches.gather.shape[0] == 18  # two samples, one 9-slot patch each
    torch.testing.assert_close(attn(x.feats, patches), _attention_loop(attn, x.feats, level, 0, 64),
                               rtol=1e-10, atol=1e-10)


def test_serialized_attention_gradients():
    coords = _small_level(counts=(19, 3))
    feats = torch.randn(coords.shape[0], 4, dtype=torch.float64, requires_grad=True)
    attn = SerializedAttention(4, heads=2).double()
    level = LevelSerialization.build(SparseTensor(coords, feats.detach()), ("hilbert",), shuffle=False)
    patches = level.for_block(0, 8)
    torch.autograd.gradcheck(lambda f: attn(f, patches), (feats,))


def _real_scan_tensor(device="cpu", voxel=0.4, half_extent=10.0, copies=1):
    raw = np.fromfile(realdata_path("spvnas/assets/000000.bin"), dtype=np.float32).reshape(-1, 4)
    pts = torch.from_numpy(raw)
    pts = pts[(pts[:, :2].abs() < half_extent).all(1)]
    clouds = [pts] + [pts * torch.tensor([-1.0, 1.0, 1.0, 1.0]) for _ in range(copies - 1)]
    points = torch.cat(clouds).to(device)
    batch = torch.cat([torch.full((len(c),), b, dtype=torch.long) for b, c in enumerate(clouds)]).to(device)
    coords, p2v, _ = ops.voxelize(points, batch, voxel)
    feats = ops.pool_to_voxels(points, p2v, coords.shape[0], "mean")
    return coords, feats


def test_forward_backward_on_real_scan(device):
    torch.manual_seed(0)
    coords, feats = _real_scan_tensor(device)
    model = PointTransformerV3.from_preset("cpu_tiny").to(device)
    out = model(SparseTensor(coords, feats))
    assert out.feats.shape == (coords.shape[0], 32) and torch.equal(out.coords, coords)
    assert torch.isfinite(out.feats).all()
    out.feats.square().mean().backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, f"no/non-finite gradient for {missing[:5]}"
    assert all(float(p.grad.abs().sum()) > 0 for name, p in model.named_parameters() if name.endswith("qkv.weight"))


def test_full_size_preset_forward_on_cpu():
    """Pointcept's outdoor sizes (5 levels, 1024-voxel patches) run on the CPU at a coarse voxel."""
    coords, feats = _real_scan_tensor(voxel=0.8, half_extent=20.0)
    model = PointTransformerV3.from_preset("pointcept_outdoor").eval()
    with torch.no_grad():
        out = model(SparseTensor(coords, feats))
    assert out.feats.shape == (coords.shape[0], 64) and torch.isfinite(out.feats).all()


def test_samples_do_not_interact_and_decoupled_norms_route_per_dataset():
    """Eval mode: a sample's output is the same alone or in a mixed-dataset batch (patches, the CPE
    convolution and pooling stay inside a sample); the dataset id selects the norm statistics."""
    torch.manual_seed(0)
    coords, feats = _real_scan_tensor(voxel=0.6, half_extent=8.0, copies=2)
    model = PointTransformerV3.from_preset("cpu_tiny", norm_layer=decoupled_norm_layer(2)).eval()
    randomise_norm_statistics(model)
    first = coords[:, 0] == 0
    with torch.no_grad():
        mixed = model(SparseTensor(coords, feats, sample_domain=torch.tensor([0, 1]))).feats
        alone = model(SparseTensor(coords[first], feats[first], sample_domain=torch.tensor([0]))).feats
        other_domain = model(SparseTensor(coords[first], feats[first], sample_domain=torch.tensor([1]))).feats
    torch.testing.assert_close(mixed[first], alone, rtol=1e-4, atol=1e-4)
    assert (other_domain - alone).abs().max() > 1e-2
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, DecoupledBatchNorm):
                for t in (m.weight, m.bias, m.running_mean, m.running_var):
                    t.copy_(t.flip(0))
        swapped = model(SparseTensor(coords[first], feats[first], sample_domain=torch.tensor([0]))).feats
    torch.testing.assert_close(swapped, other_domain, rtol=1e-5, atol=1e-5)


def test_orders_shuffle_in_training_only():
    coords, feats = _real_scan_tensor(voxel=0.6, half_extent=8.0)
    model = PointTransformerV3.from_preset("cpu_tiny")
    x = SparseTensor(coords, feats)
    perms = {tuple(LevelSerialization.build(x, model.orders, shuffle=True).order_perm) for _ in range(20)}
    assert len(perms) > 1 and all(sorted(p) == [0, 1, 2, 3] for p in perms)
    model.eval()
    randomise_norm_statistics(model)
    with torch.no_grad():
        a, b = model(SparseTensor(coords, feats)).feats, model(SparseTensor(coords, feats)).feats
    assert torch.equal(a, b)
    # The order matters: another order list gives another output.
    model.orders = ("hilbert",)
    with torch.no_grad():
        c = model(SparseTensor(coords, feats)).feats
    assert (c - a).abs().max() > 1e-4


def test_input_errors():
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0]], dtype=torch.int32)
    model = PointTransformerV3.from_preset("cpu_tiny")
    with pytest.raises(ValueError, match="stride-1"):
        model(SparseTensor(coords, torch.randn(2, 4), stride=2))
    with pytest.raises(ValueError, match="enc_heads has 2 entries"):
        PointTransformerV3.from_preset("cpu_tiny", enc_heads=(1, 2))
    with pytest.raises(ValueError, match="do not split into"):
        PointTransformerV3.from_preset("cpu_tiny", enc_heads=(3, 2, 4))
    with pytest.raises(ValueError, match="orders must be"):
        PointTransformerV3.from_preset("cpu_tiny", orders=("peano",))


def test_base_config_block_is_the_pointcept_outdoor_preset():
    base = load_config("base").model.backbone.ptv3
    for key, value in PTV3_PRESETS["pointcept_outdoor"].items():
        assert (list(base[key]) if isinstance(value, tuple) else base[key]) == (list(value) if isinstance(value, tuple) else value), key


@CUDA
def test_cpu_cuda_agree_in_eval_mode():
    coords, feats = _real_scan_tensor()
    model = PointTransformerV3.from_preset("cpu_tiny").eval()
    randomise_norm_statistics(model)
    with torch.no_grad():
        cpu = model(SparseTensor(coords, feats)).feats
        gpu = model.cuda()(SparseTensor(coords.cuda(), feats.cuda())).feats
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-3, atol=1e-3)


@CUDA
def test_amp_training_step_on_cuda():
    coords, feats = _real_scan_tensor("cuda", voxel=0.1, half_extent=20.0, copies=2)
    model = PointTransformerV3.from_preset("pointcept_outdoor").cuda()
    with torch.autocast("cuda", dtype=torch.float16):
        out = model(SparseTensor(coords, feats))
        loss = out.feats.float().square().mean()
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in model.parameters())


# ---- config and training ---------------------------------------------------------------------------


def test_build_model_from_config():
    for preset in ("m3net-data-ptv3", "m3net-ptv3"):
        cfg = load_config(preset)
        assert cfg.model.backbone.name == "ptv3" and cfg.model.norm.type == "decoupled"
    cfg = load_config("m3net-data-ptv3")
    model = build_model(cfg.model, torch.ones(3, 5, dtype=torch.bool))
    assert isinstance(model.backbone, PointTransformerV3)
    assert model.backbone.out_channels == 64 and model.head[-1].in_features == 64
    assert model.backbone.stem_norm.num_domains == 3  # decoupled BN, one set per dataset
    full = load_config("m3net-ptv3")
    assert full.alignment.p2t == full.alignment.v2t == full.alignment.i2p == 1.0
    assert full.feature_alignment.enabled and full.model.head.type == "text"


TINY_PTV3 = (
    "model.backbone.ptv3.enc_channels=[8, 8, 8]",
    "model.backbone.ptv3.enc_heads=[1, 1, 2]",
    "model.backbone.ptv3.dec_channels=[8, 8]",
    "model.backbone.ptv3.dec_heads=[1, 1]",
)


def test_two_iteration_training_of_the_ptv3_preset(tmp_path_factory, tmp_path):
    changed = train_preset_two_iterations("quickstart-ptv3", tmp_path_factory.mktemp("synthetic"), tmp_path, TINY_PTV3,
                                          PointTransformerV3)
    assert any("attn.qkv" in k for k in changed) and any("cpe_conv" in k for k in changed)
    assert any("down" in k for k in changed) and any("up" in k for k in changed)


def test_checkpointed_blocks_give_the_same_step():
    """Activation checkpointing changes what backward keeps, not the numbers: same output, same
    gradients (drop-path masks and order shuffles replayed), running statistics updated once."""
    coords, feats = _real_scan_tensor(voxel=0.6, half_extent=8.0, copies=2)
    results = []
    for checkpoint in (False, True):
        torch.manual_seed(0)
        model = PointTransformerV3.from_preset("cpu_tiny", norm_layer=decoupled_norm_layer(2, sync=False),
                                               drop_path=0.3, checkpoint=checkpoint).double().train()
        assert all(block.checkpoint == checkpoint for stage in (*model.enc, *model.dec) for block in stage.blocks)
        torch.manual_seed(1)
        x = SparseTensor(coords, feats.double().requires_grad_(), sample_domain=torch.tensor([0, 1]))
        out = model(x).feats
        out.square().mean().backward()
        results.append(training_step_record(model, out, input=x.feats))
    assert_same_training_step(*results)


def test_checkpoint_is_a_config_key():
    tiny = ["model.backbone.ptv3.enc_depths=[1, 1, 1]", "model.backbone.ptv3.enc_patch_size=[16, 16, 16]",
            "model.backbone.ptv3.dec_depths=[1, 1]", "model.backbone.ptv3.dec_patch_size=[16, 16]"]
    cfg = load_config("m3net-data-ptv3", ["model.backbone.ptv3.checkpoint=true", *TINY_PTV3, *tiny])
    model = build_model(cfg.model, torch.ones(3, 19, dtype=torch.bool))
    blocks = [b for stage in (*model.backbone.enc, *model.backbone.dec) for b in stage.blocks]
    assert blocks and all(b.checkpoint for b in blocks)
