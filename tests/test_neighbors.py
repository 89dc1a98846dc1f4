"""Neighbour family: knn_query vs brute force, gather_neighbors (+ gradients), grid pooling."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import m3net
from m3net.ops import reference_neighbors as ref
from conftest import CUDA, realdata_path

ops = m3net.ops


def sample_inputs():
    """(name, points, batch, k) cases shared by every kNN test (CPU tensors)."""
    g = torch.Generator().manual_seed(0)

    def rand(*shape):
        return torch.rand(*shape, generator=g)

    yield "uniform", (rand(1500, 3) - 0.5) * 20, torch.zeros(1500, dtype=torch.long), 16
    # Interleaved samples of very different density and extent.
    pts = torch.cat([rand(700, 3) * 2, rand(500, 3) * 50 - 25, rand(300, 3) * torch.tensor([40.0, 40.0, 0.01])])
    batch = torch.cat([torch.zeros(700), torch.ones(500), torch.full((300,), 2.0)]).long()
    perm = torch.randperm(1500, generator=g)
    yield "interleaved_samples", pts[perm], batch[perm], 16
    # Integer lattice with duplicates: many exactly equal distances (ties broken by index).
    yield "ties", torch.randint(0, 5, (400, 3), generator=g).float(), torch.randint(0, 2, (400,), generator=g), 16
    # Samples with fewer points than k, a single point, and an empty sample (index 2 unused).
    small = torch.cat([rand(5, 3), rand(1, 3) + 3, rand(40, 3) * 4])
    yield "fewer_than_k_and_empty", small, torch.tensor([0] * 5 + [1] + [3] * 40), 8
    # LiDAR-like density: a dense ground patch, a sparse far ring and two isolated outliers.
    near = torch.cat([rand(900, 2) * 6 - 3, rand(900, 1) * 0.05], 1)
    angle = rand(300) * 6.283
    far = torch.stack([40 * angle.cos(), 40 * angle.sin(), rand(300)], 1)
    outliers = torch.tensor([[100.0, -80.0, 5.0], [-60.0, 90.0, -3.0]])
    yield "density_and_outliers", torch.cat([near, far, outliers]), torch.zeros(1202, dtype=torch.long), 16
    yield "k1", rand(300, 3), torch.zeros(300, dtype=torch.long), 1
    yield "k64", rand(600, 3) * 3, torch.randint(0, 2, (600,), generator=g), 64
    yield "float64_wide_columns", ((rand(500, 5) - 0.5) * 7).double(), torch.zeros(500, dtype=torch.long), 12
    yield "non_contiguous", ((rand(400, 6) - 0.5) * 3)[:, ::2], torch.zeros(400, dtype=torch.long), 10
    yield "all_identical", torch.ones(30, 3), torch.zeros(30, dtype=torch.long), 8


CASES = [c[0] for c in sample_inputs()]


def _case(name):
    return next(c for c in sample_inputs() if c[0] == name)


def _on(device, *tensors):
    return [t.to(device) for t in tensors]


@pytest.mark.parametrize("case", CASES)
def test_knn_matches_brute_force(case, device):
    _, points, batch, k = _case(case)
    index, distance = ops.knn_query(*_on(device, points, batch), k)
    ref_index, ref_distance = ref.knn_reference(points, batch, k)
    assert index.dtype == torch.long and distance.dtype == points.dtype and index.shape == (points.shape[0], k)
    # Exact: same neighbours in the same (distance, index) order, bitwise-equal distances.
    assert torch.equal(index.cpu(), ref_index)
    assert torch.equal(distance.cpu(), ref_distance)


def test_knn_padding_and_sample_isolation():
    _, points, batch, k = _case("fewer_than_k_and_empty")
    index, distance = ops.knn_query(points, batch, k)
    assert (index[:5, :5] >= 0).all() and (index[:5, 5:] == -1).all() and torch.isinf(distance[:5, 5:]).all()
    assert index[5].tolist() == [5] + [-1] * (k - 1) and distance[5, 0] == 0
    valid = index >= 0
    assert torch.equal(batch[index[valid]], batch.view(-1, 1).expand(-1, k)[valid])


def test_knn_real_scan(device):
    raw = np.fromfile(realdata_path("spvnas/assets/000000.bin"), dtype=np.float32).reshape(-1, 4)
    points = torch.from_numpy(raw[:, :3].copy())
    coords, _, _ = ops.voxelize(points, None, 0.1)
    centres = ((coords[:, 1:].double() + 0.5) * 0.1).float()
    batch = torch.zeros(centres.shape[0], dtype=torch.long)
    index, distance = ops.knn_query(*_on(device, centres, batch), 16)
    queries = torch.randperm(centres.shape[0], generator=torch.Generator().manual_seed(0))[:400]
    d2 = ref.squared_distances(centres[queries], centres)
    order = torch.sort(d2, dim=1, stable=True)
    assert torch.equal(index[queries.to(device)].cpu(), order.indices[:, :16])
    assert torch.equal(distance[queries.to(device)].cpu(), ref.correctly_rounded_sqrt(order.values[:, :16]).float())


def test_knn_empty_input(device):
    index, distance = ops.knn_query(torch.empty(0, 3, device=device), None, 4)
    assert index.shape == (0, 4) and distance.shape == (0, 4)


def test_knn_thread_count_does_not_change_result():
    _, points, batch, k = _case("interleaved_samples")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = ops.knn_query(points, batch, k)
        torch.set_num_threads(2)
        two = ops.knn_query(points, batch, k)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one.index, two.index) and torch.equal(one.distance, two.distance)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda p, b, k: (p.index_fill(0, torch.tensor([7]), float("nan")), b, k), "point 7 has a non-finite"),
        (lambda p, b, k: (p.index_fill(0, torch.tensor([3]), float("inf")), b, k), "point 3 has a non-finite"),
        (lambda p, b, k: (p, b.index_fill(0, torch.tensor([5]), -1), k), "point 5 has batch index -1"),
        (lambda p, b, k: (p, b.index_fill(0, torch.tensor([2]), 40000), k), "point 2 has batch index 40000"),
        (lambda p, b, k: (p, b, 0), r"`k` must be in \[1, 64\]"),
        (lambda p, b, k: (p, b, 65), r"`k` must be in \[1, 64\]"),
        (lambda p, b, k: (p.int(), b, k), "float32 or float64"),
        (lambda p, b, k: (p[:, :2], b, k), r"\[N, >=3\]"),
        (lambda p, b, k: (p, b.int(), k), "`batch` must be Long"),
        (lambda p, b, k: (p, b[:-1], k), "entries but `points` has"),
    ],
)
def test_knn_bad_inputs(mutate, match, device):
    points, batch = torch.rand(20, 3), torch.zeros(20, dtype=torch.long)
    p, b, k = mutate(points, batch, 4)
    with pytest.raises(ValueError, match=match):
        torch.ops.m3net.knn_query(p.to(device), b.to(device), k)


@CUDA
def test_knn_mixed_devices():
    with pytest.raises(ValueError, match="same device"):
        torch.ops.m3net.knn_query(torch.rand(5, 3, device="cuda"), torch.zeros(5, dtype=torch.long), 2)


def test_knn_opcheck(device):
    for _, points, batch, k in sample_inputs():
        torch.library.opcheck(torch.ops.m3net.knn_query.default, (*_on(device, points, batch), k))


@CUDA
@pytest.mark.parametrize("case", CASES)
def test_knn_cpu_cuda_agree(case):
    _, points, batch, k = _case(case)
    cpu = ops.knn_query(points, batch, k)
    gpu = ops.knn_query(points.cuda(), batch.cuda(), k)
    assert torch.equal(cpu.index, gpu.index.cpu()) and torch.equal(cpu.distance, gpu.distance.cpu())


# ---- gather_neighbors ---------------------------------------------------------------------------


def gather_inputs(dtype=torch.float32):
    g = torch.Generator().manual_seed(1)
    for m, n, k, c in [(50, 40, 8, 6), (1, 3, 4, 2), (300, 200, 16, 32), (10, 0, 4, 3)]:
        src = torch.randn(m, c, generator=g).to(dtype)
        index = torch.randint(-1, m, (n, k), generator=g)
        yield src, index


def test_gather_neighbors_matches_reference(device):
    for dtype in (torch.float32, torch.float64, torch.float16):
        for src, index in gather_inputs(dtype):
            out = ops.gather_neighbors(*_on(device, src, index))
            assert out.shape == (index.shape[0], index.shape[1], src.shape[1]) and out.dtype == dtype
            assert torch.equal(out.cpu(), ref.gather_neighbors_reference(src, index))


def test_gather_neighbors_gradcheck_and_opcheck(device):
    for src, index in gather_inputs(torch.float64):
        src, index = _on(device, src, index)
        torch.library.opcheck(torch.ops.m3net.gather_neighbors.default, (src, index))
        if src.numel() * index.numel() > 300_000:  # gradcheck cost ~ inputs x outputs
            continue
        torch.autograd.gradcheck(lambda x: ops.gather_neighbors(x, index), (src.requires_grad_(),))


def test_gather_neighbors_gradient_is_the_segment_sum():
    src, index = next(gather_inputs(torch.float64))
    x = src.clone().requires_grad_()
    weights = torch.randn(*index.shape, src.shape[1], dtype=torch.float64)
    (ops.gather_neighbors(x, index) * weights).sum().backward()
    expected = torch.zeros_like(src)
    valid = index >= 0
    expected.index_add_(0, index[valid], weights[valid])
    torch.testing.assert_close(x.grad, expected)


@pytest.mark.parametrize(
    "src, index, match",
    [
        (torch.rand(5, 2), torch.tensor([[0, 5]]), r"values must lie in \[-1, 5\)"),
        (torch.rand(5, 2), torch.tensor([[-2, 0]]), r"values must lie in \[-1, 5\)"),
        (torch.rand(5, 2), torch.tensor([[0, 1]], dtype=torch.int32), "`index` must be Long"),
        (torch.rand(5, 2), torch.tensor([0, 1]), "`index` must have 2 dimensions"),
        (torch.rand(5), torch.tensor([[0, 1]]), "`src` must have 2 dimensions"),
        (torch.ones(5, 2, dtype=torch.long), torch.tensor([[0, 1]]), "float32/float64/float16/bfloat16"),
    ],
)
def test_gather_neighbors_bad_inputs(src, index, match, device):
    with pytest.raises(ValueError, match=match):
        ops.gather_neighbors(src.to(device), index.to(device))


@CUDA
def test_gather_neighbors_cpu_cuda_agree():
    for src, index in gather_inputs():
        assert torch.equal(ops.gather_neighbors(src, index), ops.gather_neighbors(src.cuda(), index.cuda()).cpu())


def test_relative_positions(device):
    _, points, batch, k = _case("fewer_than_k_and_empty")
    points, batch = _on(device, points, batch)
    index = ops.knn_query(points, batch, k).index
    rel = ops.relative_positions(points, index)
    expected = torch.where((index >= 0).unsqueeze(-1), points[index.clamp(min=0)] - points.unsqueeze(1), 0.0)
    assert torch.equal(rel, expected)


# ---- grid pooling -------------------------------------------------------------------------------


def test_grid_pool_matches_reference(device):
    g = torch.Generator().manual_seed(2)
    positions = torch.cat([torch.rand(600, 3, generator=g) * 5 - 7, torch.rand(400, 3, generator=g) * 30])
    batch = torch.cat([torch.zeros(600), torch.full((400,), 2.0)]).long()  # sample 1 empty
    pooled = ops.grid_pool(*_on(device, positions, batch), 0.75)
    cluster, ref_positions, ref_batch = ref.grid_pool_reference(positions, batch, 0.75)
    assert torch.equal(pooled.cluster.cpu(), cluster)
    assert torch.equal(pooled.batch.cpu(), ref_batch)
    torch.testing.assert_close(pooled.positions.cpu(), ref_positions)
    assert int(pooled.counts.sum()) == 1000 and pooled.num_cells == ref_positions.shape[0]
    feats = torch.randn(1000, 4, generator=g).to(device)
    cell_max = ops.pool_to_voxels(feats, pooled.cluster, pooled.num_cells, "max")
    back = ops.unpool_to_points(cell_max, pooled.cluster)
    assert bool((back >= feats).all())  # every point's feature is at most its cell's maximum


def test_grid_pool_bad_grid_size():
    with pytest.raises(ValueError, match="grid_size must be a positive finite number"):
        ops.grid_pool(torch.rand(4, 3), torch.zeros(4, dtype=torch.long), 0.0)


def test_torch_compile_fullgraph_smoke():
    def neighbour_mean(points, feats):
        index = ops.knn_query(points, None, 8).index
        return ops.gather_neighbors(feats, index).mean(dim=1)

    points, feats = torch.rand(500, 3), torch.randn(500, 5)
    compiled = torch.compile(neighbour_mean, fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(points, feats), neighbour_mean(points, feats))
