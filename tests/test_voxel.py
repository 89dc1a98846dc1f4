"""Voxel-hashing family: voxelize, hash table, segment reductions, gather."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import m3net
from m3net.ops import reference_voxel as reference
from conftest import CUDA, realdata_path

ops = m3net.ops


def sample_inputs(device: str):
    """(name, points, batch, voxel_size [B, 3]) cases shared by every voxelize test."""
    g = torch.Generator().manual_seed(0)

    def rand(*shape):
        return torch.rand(*shape, generator=g)

    pts = (rand(2000, 4) - 0.5) * 20
    yield "random", pts, torch.zeros(2000, dtype=torch.long), torch.tensor([[0.5, 0.5, 0.5]])
    dup = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.3, 0.4], [0.9, 0.9, 0.9], [-0.1, 0.0, 0.0]]).repeat(50, 1)
    yield "duplicates", dup, torch.zeros(200, dtype=torch.long), torch.tensor([[1.0, 1.0, 1.0]])
    yield "single", torch.tensor([[-3.7, 2.2, -0.01]]), torch.zeros(1, dtype=torch.long), torch.tensor([[0.1, 0.1, 0.1]])
    neg = -rand(500, 3) * 5 - 0.001
    yield "negative", neg, torch.zeros(500, dtype=torch.long), torch.tensor([[0.25, 0.25, 0.25]])
    wide = (rand(800, 8) - 0.5) * 10
    yield "non_contiguous", wide[:, ::2], torch.zeros(800, dtype=torch.long), torch.tensor([[0.3, 0.3, 0.3]])
    mixed = (rand(3000, 3) - 0.5) * 8
    batch = torch.randint(0, 3, (3000,), generator=g)
    sizes = torch.tensor([[0.05, 0.05, 0.05], [0.1, 0.1, 0.1], [0.2, 0.1, 0.05]])
    yield "mixed_voxel_sizes", mixed, batch, sizes
    yield "float64_anisotropic", mixed.double(), batch, sizes.double()
    # Every key field at full width (15 + 3 x 16 bits) plus the point index: more than 64 bits,
    # so the sort falls back to {key, index} pairs.
    far = torch.tensor([[-3276.0, -3276.0, -3276.0], [3276.0, 3276.0, 3276.0], [0.05, -0.05, 1.0], [3276.0, 3276.0, 3276.0]])
    yield "wide_extent", far, torch.tensor([0, 32767, 5, 32767]), torch.tensor([[0.1, 0.1, 0.1]])


def _on(device, *tensors):
    return [t.to(device) for t in tensors]


def _check_against_reference(points, batch, voxel_size):
    coords, p2v, counts, order = torch.ops.m3net.voxelize(points, batch, voxel_size)
    ref_coords, ref_p2v, ref_counts = reference.voxelize_reference(points.cpu(), batch.cpu(), voxel_size.cpu())
    assert coords.dtype == torch.int32 and p2v.dtype == torch.long and counts.dtype == torch.long
    torch.testing.assert_close(coords.cpu(), ref_coords, rtol=0, atol=0)
    torch.testing.assert_close(p2v.cpu(), ref_p2v, rtol=0, atol=0)
    torch.testing.assert_close(counts.cpu(), ref_counts, rtol=0, atol=0)
    assert int(counts.sum()) == points.shape[0]
    # point_order: the points grouped by voxel, ascending within each (a stable sort of p2v).
    torch.testing.assert_close(order.cpu(), torch.sort(ref_p2v, stable=True).indices, rtol=0, atol=0)


@pytest.mark.parametrize("case", [c[0] for c in sample_inputs("cpu")])
def test_voxelize_matches_reference(case, device):
    name, points, batch, voxel_size = next(c for c in sample_inputs("cpu") if c[0] == case)
    _check_against_reference(*_on(device, points, batch, voxel_size))


@pytest.mark.parametrize(
    "fixture", ["kitti_object_vis/data/object/training/velodyne/000000.bin", "spvnas/assets/000000.bin"]
)
def test_voxelize_real_scans(fixture, device):
    raw = np.fromfile(realdata_path(fixture), dtype=np.float32).reshape(-1, 4)
    points = torch.from_numpy(raw)
    batch = torch.zeros(points.shape[0], dtype=torch.long)
    _check_against_reference(*_on(device, points, batch, torch.tensor([[0.05, 0.05, 0.05]])))


def test_voxelize_wrapper_voxel_size_forms():
    points = (torch.rand(400, 3) - 0.5) * 4
    batch = torch.cat([torch.zeros(200, dtype=torch.long), torch.ones(200, dtype=torch.long)])
    full = ops.voxelize(points, batch, torch.tensor([[0.1] * 3, [0.2] * 3]))
    per_sample = ops.voxelize(points, batch, torch.tensor([0.1, 0.2]))
    for a, b in zip(full, per_sample):
        assert torch.equal(a, b)
    scalar = ops.voxelize(points, batch, 0.1)
    triple = ops.voxelize(points, batch, (0.1, 0.1, 0.1))
    for a, b in zip(scalar, triple):
        assert torch.equal(a, b)
    # Output sorted lexicographically by (b, x, y, z).
    c = scalar[0].long()
    key = ((c[:, 0] * 65536 + c[:, 1] + 32768) * 65536 + c[:, 2] + 32768) * 65536 + c[:, 3] + 32768
    assert bool((key[1:] > key[:-1]).all())


def test_voxelize_empty(device):
    coords, p2v, counts = ops.voxelize(torch.empty(0, 4, device=device), None, 0.1)
    assert coords.shape == (0, 4) and p2v.shape == (0,) and counts.shape == (0,)


@pytest.mark.parametrize(
    "mutate, error, match",
    [
        (lambda p, b, v: (p.index_fill(0, torch.tensor([7]), float("nan")), b, v), ValueError, "point 7 has a non-finite"),
        (lambda p, b, v: (p.index_fill(0, torch.tensor([3]), float("inf")), b, v), ValueError, "point 3 has a non-finite"),
        (lambda p, b, v: (p * 1e5, b, v), ValueError, "outside the voxel index range"),
        (lambda p, b, v: (p, b, torch.zeros(1, 3)), ValueError, "positive finite"),
        (lambda p, b, v: (p, b, -v), ValueError, "positive finite"),
        (lambda p, b, v: (p, b.index_fill(0, torch.tensor([5]), 2), torch.cat([v, v])), ValueError, "point 5 has batch index 2"),
        (lambda p, b, v: (p, b.index_fill(0, torch.tensor([5]), -1), v), ValueError, "point 5 has batch index -1"),
        (lambda p, b, v: (p.int(), b, v), ValueError, "float32 or float64"),
        (lambda p, b, v: (p[:, :2], b, v), ValueError, r"\[N, >=3\]"),
        (lambda p, b, v: (p, b.int(), v), ValueError, "`batch` must be Long"),
        (lambda p, b, v: (p, b[:-1], v), ValueError, "entries but `points` has"),
        (lambda p, b, v: (p, b, v.view(3)), ValueError, r"must be \[B, 3\]"),
    ],
)
def test_voxelize_bad_inputs(mutate, error, match, device):
    points = torch.rand(20, 3) * 4
    batch = torch.zeros(20, dtype=torch.long)
    voxel_size = torch.tensor([[0.1, 0.1, 0.1]])
    p, b, v = _on(device, *mutate(points, batch, voxel_size))
    with pytest.raises(error, match=match):
        torch.ops.m3net.voxelize(p, b, v)


@CUDA
def test_voxelize_mixed_devices():
    with pytest.raises(ValueError, match="same device"):
        torch.ops.m3net.voxelize(torch.rand(5, 3, device="cuda"), torch.zeros(5, dtype=torch.long), torch.ones(1, 3))


@CUDA
@pytest.mark.parametrize("case", [c[0] for c in sample_inputs("cpu")])
def test_voxelize_cpu_cuda_agree(case):
    _, points, batch, voxel_size = next(c for c in sample_inputs("cpu") if c[0] == case)
    cpu = torch.ops.m3net.voxelize(points, batch, voxel_size)
    gpu = torch.ops.m3net.voxelize(*_on("cuda", points, batch, voxel_size))
    for a, b in zip(cpu, gpu):
        assert torch.equal(a, b.cpu())


def test_voxelize_opcheck(device):
    for _, points, batch, voxel_size in sample_inputs(device):
        torch.library.opcheck(torch.ops.m3net.voxelize.default, tuple(_on(device, points, batch, voxel_size)))


# ---- hash table -------------------------------------------------------------------------------


def _unique_coords(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    coords = torch.cat([torch.randint(0, 4, (n, 1), generator=g), torch.randint(-300, 300, (n, 3), generator=g)], 1)
    return torch.unique(coords, dim=0)[torch.randperm(n, generator=g)[: n // 2].sort().values].int()


def test_hash_build_and_query(device):
    coords = _unique_coords(4000).to(device)
    table = ops.hash_build(coords)
    assert table.keys.numel() >= 2 * coords.shape[0]
    rows = table.query(coords)
    assert torch.equal(rows.cpu(), torch.arange(coords.shape[0]))
    # Shift by one voxel: found exactly when the shifted coordinate is itself present.
    shifted = coords.clone()
    shifted[:, 1] += 1
    present = {tuple(r) for r in coords.cpu().tolist()}
    expected = torch.tensor([coords.cpu().tolist().index(list(r)) if tuple(r) in present else -1 for r in shifted.cpu().tolist()])
    assert torch.equal(table.query(shifted).cpu(), expected)
    # Out-of-key-range queries are simply absent.
    far = torch.tensor([[0, 40000, 0, 0], [-1, 0, 0, 0]], dtype=torch.int32, device=device)
    assert table.query(far).tolist() == [-1, -1]


def test_hash_bad_inputs(device):
    coords = torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]], dtype=torch.int32, device=device)
    with pytest.raises(ValueError, match="appears more than once"):
        ops.hash_build(coords)
    with pytest.raises(ValueError, match="must be Int"):
        ops.hash_build(coords.long())
    with pytest.raises(ValueError, match="outside the key range"):
        ops.hash_build(torch.tensor([[-1, 0, 0, 0]], dtype=torch.int32, device=device))


def test_hash_empty_and_opcheck(device):
    table = ops.hash_build(torch.empty(0, 4, dtype=torch.int32, device=device))
    assert table.query(torch.zeros(3, 4, dtype=torch.int32, device=device)).tolist() == [-1, -1, -1]
    coords = _unique_coords(500).to(device)
    torch.library.opcheck(torch.ops.m3net.hash_build.default, (coords,))
    keys, values = torch.ops.m3net.hash_build(coords)
    torch.library.opcheck(torch.ops.m3net.hash_query.default, (keys, values, coords))


@CUDA
def test_hash_cpu_cuda_agree():
    coords = _unique_coords(3000)
    cpu_keys, cpu_vals = torch.ops.m3net.hash_build(coords)
    gpu_keys, gpu_vals = torch.ops.m3net.hash_build(coords.cuda())
    queries = coords.clone()
    queries[::3, 2] -= 1
    assert torch.equal(
        torch.ops.m3net.hash_query(cpu_keys, cpu_vals, queries),
        torch.ops.m3net.hash_query(gpu_keys, gpu_vals, queries.cuda()).cpu(),
    )


# ---- point <-> voxel features -----------------------------------------------------------------


def reduce_inputs(device: str, dtype=torch.float32):
    g = torch.Generator().manual_seed(1)
    for n, c, s in [(300, 5, 40), (50, 1, 60), (1, 3, 1), (1000, 64, 10)]:
        src = torch.randn(n, c, generator=g, dtype=dtype)
        index = torch.randint(0, s, (n,), generator=g)
        yield src.to(device), index.to(device), s


@pytest.mark.parametrize("reduce", ["sum", "mean", "max"])
def test_segment_reduce_matches_reference(reduce, device):
    for src, index, s in reduce_inputs(device):
        out = ops.segment_reduce(src, index, s, reduce)
        ref = reference.segment_reduce_reference(src.cpu(), index.cpu(), s, reduce)
        torch.testing.assert_close(out.cpu(), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("reduce", ["sum", "mean", "max"])
def test_segment_reduce_opcheck_and_gradcheck(reduce, device):
    for src, index, s in reduce_inputs(device, torch.float64):
        torch.library.opcheck(torch.ops.m3net.segment_reduce.default, (src, index, s, reduce))
        if src.numel() > 2000:  # gradcheck is O(numel^2): the small cases cover the formula
            continue
        src = src.detach().requires_grad_()
        torch.autograd.gradcheck(lambda x: ops.segment_reduce(x, index, s, reduce), (src,))


def test_gather_rows(device):
    for src, index, s in reduce_inputs(device, torch.float64):
        voxel_feats = torch.randn(s, src.shape[1], dtype=torch.float64, device=device)
        out = ops.unpool_to_points(voxel_feats, index)
        torch.testing.assert_close(out, reference.gather_rows_reference(voxel_feats, index))
        torch.library.opcheck(torch.ops.m3net.gather_rows.default, (voxel_feats, index))
        if voxel_feats.numel() + index.numel() * src.shape[1] <= 4000:  # gradcheck cost ~ inputs x outputs
            torch.autograd.gradcheck(lambda v: ops.gather_rows(v, index), (voxel_feats.requires_grad_(),))


def test_pool_roundtrip_on_voxelized_points(device):
    points = (torch.rand(5000, 4, device=device) - 0.5) * 10
    coords, p2v, counts = ops.voxelize(points, None, 0.5)
    feats = points[:, 3:].contiguous().requires_grad_()
    pooled = ops.pool_to_voxels(feats, p2v, coords.shape[0], "mean")
    back = ops.unpool_to_points(pooled, p2v)
    back.sum().backward()
    # d/dfeat_i of sum_j mean(voxel(j)) = 1 for every point: each voxel's mean appears count times.
    torch.testing.assert_close(feats.grad, torch.ones_like(feats))
    torch.testing.assert_close(pooled.squeeze(1) * counts, ops.segment_reduce(feats.detach(), p2v, coords.shape[0], "sum").squeeze(1))


@pytest.mark.parametrize("reduce", ["sum", "mean", "max"])
def test_pool_and_unpool_with_the_voxel_grouping(reduce, device):
    """voxelize's grouping gives pool/unpool (and their backwards) the same numbers as grouping
    point2voxel again, and it is really read: a grouping of other points is refused."""
    points = (torch.rand(3000, 4, generator=torch.Generator().manual_seed(4)) - 0.5).mul(6).double().to(device)
    coords, p2v, counts, grouping = ops.voxelize(points, None, 0.5, return_grouping=True)
    assert torch.equal(grouping.offsets.diff(), counts) and grouping.offsets[0] == 0
    feats = points[:, 3:].repeat(1, 3).contiguous()
    weights = torch.randn(len(points), 3, dtype=torch.float64, device=device)
    results = []
    for g in (None, grouping):
        x = feats.clone().requires_grad_()
        pooled = ops.pool_to_voxels(x, p2v, len(coords), reduce, grouping=g)
        back = ops.unpool_to_points(pooled * 2, p2v, grouping=g)
        (back * weights).sum().backward()
        results.append((pooled, back, x.grad))
    for a, b in zip(*results):
        assert torch.equal(a, b)
    if device == "cpu":
        shuffled = ops.PointGrouping(grouping.order.flip(0), grouping.offsets)
        with pytest.raises(ValueError, match="the grouping does not describe `index`"):
            ops.pool_to_voxels(feats, p2v, len(coords), reduce, grouping=shuffled)
        torch.library.opcheck(torch.ops.m3net.segment_reduce.default,
                              (feats, p2v, len(coords), reduce, grouping.order, grouping.offsets))
        few = points[:60]
        c, p, _, g = ops.voxelize(few, None, 1.0, return_grouping=True)
        torch.autograd.gradcheck(lambda v: ops.unpool_to_points(ops.pool_to_voxels(v, p, len(c), reduce, g), p, g),
                                 (few[:, :2].clone().requires_grad_(),))


def test_reduce_bad_inputs():
    src = torch.randn(4, 2)
    with pytest.raises(ValueError, match=r"`index`\[3\] = 3 is outside \[0, 3\)"):
        ops.segment_reduce(src, torch.tensor([0, 1, 2, 3]), 3)
    with pytest.raises(ValueError, match="'sum', 'mean' or 'max'"):
        ops.segment_reduce(src, torch.tensor([0, 1, 2, 2]), 3, "median")
    with pytest.raises(ValueError, match="entries but `src` has"):
        ops.segment_reduce(src, torch.tensor([0, 1]), 3)
    with pytest.raises(ValueError, match=r"`index`\[0\] = 4 is outside \[0, 4\)"):
        ops.gather_rows(src, torch.tensor([4]))


@CUDA
@pytest.mark.parametrize("reduce", ["sum", "mean", "max"])
def test_segment_reduce_cpu_cuda_agree(reduce):
    for src, index, s in reduce_inputs("cpu"):
        cpu = torch.ops.m3net.segment_reduce(src, index, s, reduce)
        gpu = torch.ops.m3net.segment_reduce(src.cuda(), index.cuda(), s, reduce)
        torch.testing.assert_close(gpu[0].cpu(), cpu[0], rtol=1e-4, atol=1e-5)
        assert torch.equal(gpu[1].cpu(), cpu[1])


def test_torch_compile_fullgraph_smoke():
    def voxel_mean_features(points):
        coords, p2v, counts = ops.voxelize(points, None, 0.5)
        pooled = ops.pool_to_voxels(points[:, 3:], p2v, coords.shape[0], "mean")
        return ops.unpool_to_points(pooled, p2v)

    points = (torch.rand(1000, 4) - 0.5) * 10
    with torch._dynamo.config.patch(capture_dynamic_output_shape_ops=True):
        compiled = torch.compile(voxel_mean_features, fullgraph=True, backend="aot_eager")
        torch.testing.assert_close(compiled(points), voxel_mean_features(points))


def test_hash_layout_is_canonical(device):
    """Ordered insertion: the key layout depends only on the key set, not on row order or threads."""
    coords = _unique_coords(6000, seed=3).to(device)
    perm = torch.randperm(coords.shape[0], generator=torch.Generator().manual_seed(0)).to(device)
    keys_a, values_a = torch.ops.m3net.hash_build(coords)
    keys_b, values_b = torch.ops.m3net.hash_build(coords[perm])
    assert torch.equal(keys_a, keys_b)
    # Values are row ids of the respective inputs: the same slot holds the same coordinate.
    filled = keys_a >= 0
    assert torch.equal(perm[values_b[filled]], values_a[filled])
    if device == "cpu":
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            assert torch.equal(torch.ops.m3net.hash_build(coords)[0], keys_a)
        finally:
            torch.set_num_threads(threads)


def test_voxelize_parallel_path_matches_reference():
    """Inputs past the serial threshold take the partitioned multi-threaded path."""
    g = torch.Generator().manual_seed(7)
    points = (torch.rand(300_000, 3, generator=g) - 0.5) * torch.tensor([100.0, 100.0, 8.0])
    batch = torch.randint(0, 3, (300_000,), generator=g)
    voxel_size = torch.tensor([[0.05] * 3, [0.1] * 3, [0.2, 0.2, 0.1]])
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        _check_against_reference(points, batch, voxel_size)
    finally:
        torch.set_num_threads(threads)


def _points_on_voxel_boundaries(voxel: float, dtype: torch.dtype, count: int = 3000) -> torch.Tensor:
    """Multiples of `voxel` and values a few ulps around them: in float64, floor(p * (1 / voxel))
    and floor(p / voxel) disagree for some of them."""
    rng = np.random.default_rng(11)
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    exact = (rng.integers(-3000, 3000, size=(count, 3)) * voxel).astype(np_dtype)
    p = exact
    for _ in range(3):  # walk each value up to 3 ulps either way
        step = rng.integers(-1, 2, size=p.shape)
        p = np.where(step > 0, np.nextafter(p, np_dtype(np.inf)), np.where(step < 0, np.nextafter(p, np_dtype(-np.inf)), p))
    return torch.from_numpy(np.concatenate([exact, p]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("voxel", [0.05, 0.1, 0.07, 0.13])
def test_voxelize_cpu_exact_on_voxel_boundaries(voxel, dtype):
    """Points within a few ulps of voxel boundaries land where floor(p / size) puts them, also
    where a multiplied reciprocal would round across the boundary; every point layout."""
    points = _points_on_voxel_boundaries(voxel, dtype)
    if dtype == torch.float64:  # float32 points are never that close to a multiple of these sizes
        p64 = points.numpy()
        assert (np.floor(p64 * (1.0 / voxel)) != np.floor(p64 / voxel)).any(), "no row a reciprocal gets wrong"
    batch = torch.zeros(points.shape[0], dtype=torch.long)
    size = torch.tensor([[voxel] * 3], dtype=torch.float64)
    wide = torch.cat([points, torch.full_like(points, float("nan"))], dim=1)  # [N, 6]; NaNs never read
    layouts = {"rows of 3": points, "rows of 4": wide[:, :4].contiguous(), "strided": wide[:, :3],
               "column-major": points.t().contiguous().t()}
    layouts["rows of 4"][:, 3] = float("nan")
    for name, pts in layouts.items():
        _check_against_reference(pts, batch, size)
    # Per-sample sizes (the scalar path with a reciprocal per sample).
    batch2 = torch.arange(points.shape[0]) % 2
    _check_against_reference(points, batch2, torch.tensor([[voxel] * 3, [voxel * 2] * 3], dtype=torch.float64))


@pytest.mark.parametrize("num_points", [1, 2, 3, 4, 5, 7, 13, 1001])
@pytest.mark.parametrize("columns", [3, 4])
def test_voxelize_cpu_row_blocks_and_tails(num_points, columns):
    """Contiguous rows go through blocks of 12 values plus a tail of up to 3 rows."""
    g = torch.Generator().manual_seed(num_points)
    points = (torch.rand(num_points, columns, generator=g) - 0.5) * 9
    batch = torch.zeros(num_points, dtype=torch.long)
    for dtype in (torch.float32, torch.float64):
        _check_against_reference(points.to(dtype), batch, torch.tensor([[0.2, 0.3, 0.1]]))
        _check_against_reference(points.to(dtype), batch + 3, torch.tensor([[0.2, 0.3, 0.1]]))
    if columns == 4:  # rows of stride 4 whose storage ends right after the last row's z
        storage = points.reshape(-1)[: 4 * num_points - 1].clone()
        view = storage.as_strided((num_points, 3), (4, 1))
        _check_against_reference(view, batch, torch.tensor([[0.2, 0.3, 0.1]]))


@pytest.mark.parametrize("columns", [3, 4])
@pytest.mark.parametrize("row", [0, 6, 12, 20])
def test_voxelize_cpu_non_finite_in_blocks_and_tail(columns, row):
    points = torch.rand(22, columns) * 4  # 22 rows: blocks, then a tail (rows 20, 21)
    batch = torch.zeros(22, dtype=torch.long)
    size = torch.tensor([[0.1, 0.1, 0.1]])
    for value in (float("nan"), float("inf"), -float("inf")):
        bad = points.clone()
        bad[row, 2] = value
        with pytest.raises(ValueError, match=f"point {row} has a non-finite coordinate"):
            torch.ops.m3net.voxelize(bad, batch, size)
    if columns == 4:  # the fourth column is never read
        ok = points.clone()
        ok[:, 3] = float("nan")
        _check_against_reference(ok, batch, size)
    bad_batch = batch.clone()
    bad_batch[row] = -1
    with pytest.raises(ValueError, match=f"point {row} has batch index -1"):
        torch.ops.m3net.voxelize(points, bad_batch, size)


def test_voxelize_cpu_extreme_voxel_sizes():
    """Sizes whose reciprocal is not a normal double (every row divides) and tiny sizes."""
    g = torch.Generator().manual_seed(3)
    signs = torch.randint(0, 2, (50, 3), generator=g) * 2 - 1
    huge_points = signs * torch.rand(50, 3, generator=g, dtype=torch.float64) * 1e308
    batch = torch.zeros(50, dtype=torch.long)
    _check_against_reference(huge_points, batch, torch.tensor([[1.7e308, 1e308, 5e307]], dtype=torch.float64))
    tiny_points = (torch.rand(50, 3, generator=g, dtype=torch.float64) - 0.5) * 1e-296
    _check_against_reference(tiny_points, batch, torch.tensor([[1e-300, 3e-300, 1e-299]], dtype=torch.float64))
    subnormal = torch.tensor([[5e-324, 5e-324, 5e-324]], dtype=torch.float64)
    _check_against_reference(torch.zeros(4, 3, dtype=torch.float64), torch.zeros(4, dtype=torch.long), subnormal)
    few_units = torch.tensor([[6.0, -3.0, 0.0], [1.0, 2.0, -7.0]], dtype=torch.float64) * 5e-324
    _check_against_reference(few_units, torch.zeros(2, dtype=torch.long), subnormal)


@pytest.mark.parametrize("columns", [3, 4])
def test_voxelize_parallel_path_shared_size_rows(columns):
    """The multi-threaded path with one shared size and contiguous rows (blocks per chunk)."""
    g = torch.Generator().manual_seed(5)
    n = 300_001
    points = (torch.rand(n, columns, generator=g) - 0.5) * torch.tensor([100.0, 100.0, 8.0, 1.0][:columns])
    batch = torch.randint(0, 2, (n,), generator=g)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        _check_against_reference(points, batch, torch.tensor([[0.05, 0.05, 0.05]]))
        serial_free = torch.ops.m3net.voxelize(points, batch, torch.tensor([[0.05, 0.05, 0.05]]))
        torch.set_num_threads(1)
        serial = torch.ops.m3net.voxelize(points, batch, torch.tensor([[0.05, 0.05, 0.05]]))
        for a, b in zip(serial_free, serial):
            assert torch.equal(a, b)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("layout", ["tall columns", "columns in reverse", "flat", "many columns"])
def test_voxelize_cpu_column_sort(layout):
    """The serial path sorts by the bits above z and then puts each voxel column in z order when
    that saves a radix pass: short columns by insertion, tall or badly ordered ones whole."""
    g = torch.Generator().manual_seed(9)
    if layout == "tall columns":  # 6 columns of ~700 points each, z random
        xy = torch.randint(0, 3, (4000, 2), generator=g).double() * 0.5
        points = torch.cat([xy, torch.rand(4000, 1, generator=g, dtype=torch.float64) * 200], dim=1)
    elif layout == "columns in reverse":  # z descending within each column: every point moves
        z = torch.arange(3000, 0, -1, dtype=torch.float64)[:, None] * 0.1
        points = torch.cat([torch.zeros(3000, 1, dtype=torch.float64), (torch.arange(3000)[:, None] % 4) * 1.0, z], dim=1)
    elif layout == "flat":  # z is one value: nothing to gain, plain radix passes
        points = torch.cat([torch.rand(3000, 2, generator=g) * 40, torch.full((3000, 1), 0.01)], dim=1)
    else:
        points = (torch.rand(20000, 3, generator=g) - 0.5) * torch.tensor([300.0, 300.0, 20.0])
    batch = torch.zeros(points.shape[0], dtype=torch.long)
    _check_against_reference(points, batch, torch.tensor([[0.1, 0.1, 0.1]]))
