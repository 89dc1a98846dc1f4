"""submanifold_conv: the submanifold convolution computed from its neighbour table (implicit GEMM).

Oracles: dense ``torch.nn.functional.conv3d`` at the active voxels (float64, CPU), and the pair-list
op ``sparse_conv`` in float64 on the CPU for the CUDA tensor-core kernels, evaluated on the same
fp16/bf16-rounded inputs, so the tolerance only has to cover the output rounding.
"""
from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

import m3net
from m3net.ops.kernel_map import build_submanifold_map
from m3net.ops.sparse_conv import CONV_ALGORITHMS, sparse_conv, submanifold_conv, use_conv_algorithm
from m3net.sparse import SparseTensor, SubMConv3d
from conftest import CUDA


def sample_inputs(device: str, channels: int = 3, dtype=torch.float64):
    """(name, coords int32 [M, 4], feats [M, channels], kernel_size, dilation, grid size) cases."""
    g = torch.Generator().manual_seed(0)

    def grid(batch: int, size: int, density: float) -> torch.Tensor:
        return (torch.rand(batch, size, size, size, generator=g) < density).nonzero().to(torch.int32)

    def case(name, coords, kernel_size, dilation, size):
        feats = torch.randn(len(coords), channels, generator=g, dtype=torch.float64).to(dtype)
        return name, coords.to(device), feats.to(device), kernel_size, dilation, size

    yield case("sparse_batch2", grid(2, 8, 0.3), 3, 1, 8)
    yield case("dense", grid(1, 7, 0.9), 3, 1, 7)
    sparse = grid(2, 8, 0.3)
    yield case("unsorted_rows", sparse[torch.randperm(len(sparse), generator=g)], 3, 1, 8)
    yield case("kernel5", grid(1, 8, 0.4), 5, 1, 8)
    yield case("dilation2", grid(2, 9, 0.4), 3, 2, 9)
    yield case("isolated_voxels", torch.tensor([[0, 0, 0, 0], [0, 4, 4, 4], [1, 0, 7, 2]], dtype=torch.int32), 3, 1, 8)


CASES = [c[0] for c in sample_inputs("cpu")]


def _case(name, device="cpu", channels=3, dtype=torch.float64):
    return next(c for c in sample_inputs(device, channels, dtype) if c[0] == name)[1:]


def _dense_conv_at(coords, feats, weight, kernel_size, dilation, size):
    """conv3d over the zero-filled grid, read at the active voxels (the submanifold definition)."""
    batch = int(coords[:, 0].max()) + 1
    grid = feats.new_zeros(batch, feats.shape[1], size, size, size)
    c = coords.long()
    grid[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]] = feats
    k = kernel_size
    w = weight.reshape(k, k, k, weight.shape[1], weight.shape[2]).permute(4, 3, 0, 1, 2)
    out = F.conv3d(grid, w, padding=dilation * (k // 2), dilation=dilation)
    return out[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]]


@pytest.mark.parametrize("case", CASES)
def test_matches_dense_conv3d_forward_and_gradients(case):
    coords, feats, k, dilation, size = _case(case)
    kmap = build_submanifold_map(coords, k, dilation)
    feats = feats.requires_grad_(True)
    weight = torch.randn(k**3, feats.shape[1], 4, dtype=torch.float64, requires_grad=True)
    out = submanifold_conv(feats, weight, kmap.neighbors)
    expected = _dense_conv_at(coords, feats, weight, k, dilation, size)
    torch.testing.assert_close(out, expected)
    upstream = torch.randn_like(out)
    got = torch.autograd.grad(out, (feats, weight), upstream)
    want = torch.autograd.grad(expected, (feats, weight), upstream)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)


def test_gradcheck_float64():
    coords, feats, k, dilation, _ = _case("sparse_batch2")
    coords, feats = coords[:40], feats[:40, :2]
    nbr = build_submanifold_map(coords, 3).neighbors
    weight = torch.randn(27, 2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: submanifold_conv(f, w, nbr), (feats.requires_grad_(True), weight))


OPCHECK_CASES = [
    pytest.param("cpu", torch.float32, 3, id="cpu-fp32"),
    pytest.param("cuda", torch.float32, 3, marks=CUDA, id="cuda-fp32-chunked"),
    pytest.param("cuda", torch.float16, 16, marks=CUDA, id="cuda-fp16-tensor-cores"),
]


@pytest.mark.parametrize("device,dtype,channels", OPCHECK_CASES)
def test_opcheck(device, dtype, channels):
    coords, feats, *_ = _case("sparse_batch2", device, channels, dtype)
    nbr = build_submanifold_map(coords, 3).neighbors
    weight = torch.randn(27, channels, 16, device=device, dtype=dtype, requires_grad=True)
    torch.library.opcheck(torch.ops.m3net.submanifold_conv.default, (feats.requires_grad_(True), weight, nbr))


@pytest.mark.parametrize("case", ["sparse_batch2", "dense", "kernel5"])
def test_same_numbers_as_the_pair_gemm(case, device):
    """Both algorithms of sparse_conv on one map, every backend (CUDA float64 takes the chunked path)."""
    coords, feats, k, dilation, _ = _case(case, device, 5)
    kmap = build_submanifold_map(coords, k, dilation)
    weight = torch.randn(k**3, 5, 6, device=device, dtype=torch.float64)
    outputs = {}
    for algorithm in ("pair-gemm", "implicit-gemm"):
        f, w = feats.clone().requires_grad_(True), weight.clone().requires_grad_(True)
        with use_conv_algorithm(algorithm):
            out = sparse_conv(f, w, kmap)
        outputs[algorithm] = (out, *torch.autograd.grad(out.square().sum(), (f, w)))
    for got, want in zip(outputs["implicit-gemm"], outputs["pair-gemm"]):
        torch.testing.assert_close(got, want)


def test_algorithm_choice(monkeypatch):
    import m3net.ops.sparse_conv as module

    coords, feats, *_ = _case("sparse_batch2", "cpu", 16, torch.float32)
    kmap = build_submanifold_map(coords, 3)
    weight = torch.randn(27, 16, 16)
    calls = []
    original = module.submanifold_conv
    monkeypatch.setattr(module, "submanifold_conv", lambda f, w, n: calls.append(f.dtype) or original(f, w, n))
    sparse_conv(feats, weight, kmap)  # auto on the CPU: the pair GEMM
    assert calls == []
    with use_conv_algorithm("implicit-gemm"):
        sparse_conv(feats, weight, kmap)
    assert calls == [torch.float32]
    with use_conv_algorithm("implicit-gemm"):  # a map without a neighbour table keeps its pairs
        sparse_conv(feats, torch.randn(8, 16, 16), m3net.ops.kernel_map.build_downsample_map(coords, 2)[1])
    assert calls == [torch.float32]
    with pytest.raises(ValueError, match="unknown sparse-convolution algorithm 'fast'"):
        with use_conv_algorithm("fast"):
            pass
    assert CONV_ALGORITHMS[0] == "auto"


def test_layer_uses_the_table_of_its_own_level(device):
    """A SubMConv3d under the implicit GEMM gives the pair GEMM's output on a two-level tensor."""
    coords, feats, *_ = _case("sparse_batch2", device, 16, torch.float32)
    layer = SubMConv3d(16, 16).to(device)
    outs = []
    for algorithm in ("pair-gemm", "implicit-gemm"):
        with use_conv_algorithm(algorithm):
            outs.append(layer(SparseTensor(coords, feats)).feats)
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-4, atol=1e-4)


def test_pairs_are_packed_once_on_first_use():
    coords, *_ = _case("sparse_batch2")
    packed = build_submanifold_map(coords, 3)
    calls = []

    def pack():
        calls.append(1)
        return packed.pairs

    lazy = m3net.ops.kernel_map.KernelMap(len(coords), len(coords), 27, 13, pack, neighbors=packed.neighbors)
    assert not lazy.pairs_packed and calls == []
    assert lazy.group_rows == packed.group_rows and torch.equal(lazy.in_idx, packed.in_idx)
    assert lazy.pairs_packed and calls == [1]


@CUDA
def test_a_network_on_the_implicit_gemm_never_packs_its_submanifold_pairs():
    """fp16 autocast on the implicit GEMM: the k3 map stays a table (no pair packing, no host sync),
    with the 4-channel input too."""
    coords = _random_voxels(3000, 24, seed=4).cuda()
    x = SparseTensor(coords, torch.randn(len(coords), 4, device="cuda"))
    layers = torch.nn.Sequential(SubMConv3d(4, 32), SubMConv3d(32, 16)).cuda()
    with use_conv_algorithm("implicit-gemm"), torch.autocast("cuda", dtype=torch.float16):
        layers(x).feats.float().sum().backward()
    kmap = next(iter(x.cache.maps.values()))
    assert kmap.neighbors is not None and not kmap.pairs_packed
    with use_conv_algorithm("pair-gemm"):
        layers(x)
    assert kmap.pairs_packed and sum(kmap.pair_counts) == int((kmap.neighbors >= 0).sum()) - len(coords)


def test_transposed_map_has_no_table():
    coords, *_ = _case("sparse_batch2")
    kmap = build_submanifold_map(coords, 3)
    assert kmap.neighbors is not None and kmap.transposed().neighbors is None


# ---- the CUDA tensor-core kernels ----------------------------------------------------------

# (in, out) channels: every tile side (16/32/64 per side, BK 16 or 32), several column tiles, and
# counts that are zero-padded to multiples of 16 (a 4-channel stem, odd widths).
TENSOR_CORE_SHAPES = [(16, 16), (32, 32), (64, 64), (16, 64), (64, 16), (48, 96), (128, 32), (96, 256),
                      (4, 32), (5, 20), (33, 7)]


def _random_voxels(n: int, extent: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    coords = torch.randint(0, extent, (n, 4), generator=g, dtype=torch.int32)
    coords[:, 0] = torch.randint(0, 2, (n,), generator=g, dtype=torch.int32)
    return torch.unique(coords, dim=0)


@CUDA
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["fp16", "bf16"])
@pytest.mark.parametrize("cin,cout", TENSOR_CORE_SHAPES, ids=[f"{a}x{b}" for a, b in TENSOR_CORE_SHAPES])
def test_tensor_cores_match_float64(dtype, cin, cout):
    """Forward and both gradients against the float64 pair GEMM on the same rounded inputs, on
    ~5k voxels (many 64-row tiles, several row ranges of the weight gradient, rows with and without
    neighbours)."""
    coords = _random_voxels(6000, 24, seed=cin * 1000 + cout)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(len(coords), cin, generator=g).to(dtype)
    weight = (torch.randn(27, cin, cout, generator=g) / (27 * cin) ** 0.5).to(dtype)
    upstream = torch.randn(len(coords), cout, generator=g).to(dtype)

    cuda_map = build_submanifold_map(coords.cuda(), 3)
    f, w = feats.cuda().requires_grad_(True), weight.cuda().requires_grad_(True)
    out = submanifold_conv(f, w, cuda_map.neighbors)
    grad_f, grad_w = torch.autograd.grad(out, (f, w), upstream.cuda())

    cpu_map = build_submanifold_map(coords, 3)
    f64, w64 = feats.double().requires_grad_(True), weight.double().requires_grad_(True)
    ref = sparse_conv(f64, w64, cpu_map)
    ref_f, ref_w = torch.autograd.grad(ref, (f64, w64), upstream.double())

    eps = 2.0**-10 if dtype == torch.float16 else 2.0**-7  # the dtype's output rounding, with margin
    for name, got, want in (("out", out, ref), ("grad_feats", grad_f, ref_f), ("grad_weight", grad_w, ref_w)):
        assert got.dtype == dtype, name
        err = (got.double().cpu() - want).abs()
        bound = 2 * eps * want.abs() + eps * want.abs().max()
        assert bool((err <= bound).all()), f"{name}: max error {err.max():.3g}, scale {want.abs().max():.3g}"


@CUDA
def test_tensor_cores_are_deterministic():
    coords = _random_voxels(8000, 20, seed=3).cuda()
    nbr = build_submanifold_map(coords, 3).neighbors
    g = torch.Generator(device="cuda").manual_seed(0)
    feats = torch.randn(len(coords), 64, device="cuda", generator=g, dtype=torch.float16)
    weight = torch.randn(27, 64, 32, device="cuda", generator=g, dtype=torch.float16)
    upstream = torch.randn(len(coords), 32, device="cuda", generator=g, dtype=torch.float16)
    runs = []
    for _ in range(2):
        f, w = feats.clone().requires_grad_(True), weight.clone().requires_grad_(True)
        out = submanifold_conv(f, w, nbr)
        runs.append((out, *torch.autograd.grad(out, (f, w), upstream)))
    for first, second in zip(*runs):
        assert torch.equal(first, second)


@CUDA
def test_tensor_cores_keep_a_nonfinite_gradient_of_a_row_out_of_other_rows():
    """A row's inf gradient reaches only the weights of offsets that row has (as with the pairs)."""
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 9, 9, 9]], dtype=torch.int32, device="cuda")
    nbr = build_submanifold_map(coords, 3).neighbors
    feats = torch.ones(3, 16, device="cuda", dtype=torch.float16, requires_grad=True)
    weight = torch.ones(27, 16, 16, device="cuda", dtype=torch.float16, requires_grad=True)
    upstream = torch.zeros(3, 16, device="cuda", dtype=torch.float16)
    upstream[2] = float("inf")  # the isolated voxel: only the centre offset reads it
    out = submanifold_conv(feats, weight, nbr)
    _, grad_w = torch.autograd.grad(out, (feats, weight), upstream)
    finite = torch.isfinite(grad_w).flatten(1).all(1)
    assert not finite[13] and bool(finite[torch.arange(27, device="cuda") != 13].all())


@CUDA
def test_minkunet_implicit_gemm_matches_pair_gemm_under_autocast():
    """The model path: every submanifold layer of a MinkUNet (the 4-channel k5 stem too) takes the
    tensor-core kernels under fp16 autocast; outputs and gradients stay within fp16 noise of the
    pair GEMM."""
    from m3net.models.minkunet import MinkUNet

    torch.manual_seed(0)
    coords = _random_voxels(20000, 48, seed=7).cuda()
    feats = torch.randn(len(coords), 4, device="cuda")
    model = MinkUNet(in_channels=4, channels=(32, 32, 64, 64, 64, 32, 32, 32), layers=(1,) * 8, base_channels=16).cuda()
    results = []
    for algorithm in ("pair-gemm", "implicit-gemm"):
        model.zero_grad()
        with use_conv_algorithm(algorithm), torch.autocast("cuda", dtype=torch.float16):
            out = model(SparseTensor(coords, feats)).feats.float()
        out.square().mean().backward()
        grads = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        results.append((out.detach(), grads))
    (out_pairs, grad_pairs), (out_implicit, grad_implicit) = results
    assert (out_implicit - out_pairs).abs().max() <= 2e-2 * out_pairs.abs().max()
    assert (grad_implicit - grad_pairs).norm() <= 2e-2 * grad_pairs.norm()
