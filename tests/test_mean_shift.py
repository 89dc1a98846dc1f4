"""m3net.ops.mean_shift: agreement with scikit-learn's MeanShift(bin_seeding=True) on synthetic
blobs and on the real SemanticKITTI scan, the plain-torch reference, batching, edge cases, hostile
inputs, opcheck, torch.compile and CPU/CUDA agreement."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import m3net  # noqa: F401  -- loads the extension
from conftest import CUDA, realdata_path
from hostile_mean_shift import HOSTILE_CASES
from m3net.ops import mean_shift
from m3net.ops.reference_mean_shift import mean_shift_reference



def _sklearn(module: str):
    # Imported per test so the opcheck / CUDA tests still run where scikit-learn is missing.
    return pytest.importorskip(module, reason="scikit-learn is the oracle (scripts/setup.sh installs it)")


def sklearn_labels(x: np.ndarray, bandwidth: float, **kwargs) -> np.ndarray:
    return _sklearn("sklearn.cluster").MeanShift(bandwidth=bandwidth, bin_seeding=True, **kwargs).fit(x).labels_


def adjusted_rand_score(a, b) -> float:
    return _sklearn("sklearn.metrics").adjusted_rand_score(a, b)


def blobs(n: int, dims: int, k: int, spread: float, seed: int, box: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-box, box, (k, dims))
    return centres[rng.integers(0, k, n)] + rng.normal(0.0, spread, (n, dims))


def sample_inputs(device):
    """(points, batch, bandwidth, min_bin_freq, cluster_all, max_iter) cases shared by the tests."""
    x = torch.from_numpy(blobs(400, 3, 5, 0.6, seed=0)).to(device)
    zeros = torch.zeros(400, dtype=torch.long, device=device)
    bw = torch.tensor([1.2], dtype=torch.float64, device=device)
    yield x, zeros, bw, 1, True, 300
    yield x.float(), zeros, bw, 3, False, 300
    three = torch.arange(400, device=device) % 3  # interleaved samples, one bandwidth each
    yield x, three, torch.tensor([1.2, 2.5, 0.8], dtype=torch.float64, device=device), 1, True, 300
    yield torch.from_numpy(blobs(300, 2, 4, 0.4, seed=1)).to(device), zeros[:300], bw, 1, False, 0
    yield torch.from_numpy(blobs(200, 6, 3, 0.3, seed=2)).to(device), zeros[:200], bw, 2, True, 50
    yield x[:0], zeros[:0], bw, 1, True, 300


def as_args(case):
    points, batch, bw, min_bin_freq, cluster_all, max_iter = case
    return dict(bandwidth=bw, batch=batch, min_bin_freq=min_bin_freq, cluster_all=cluster_all, max_iter=max_iter)


@pytest.mark.parametrize(
    "dims, k, spread, bandwidth, min_bin_freq, cluster_all",
    [(1, 4, 0.5, 1.2, 1, True), (2, 6, 0.6, 1.2, 1, True), (3, 8, 0.7, 1.2, 1, True), (3, 10, 1.5, 2.5, 3, False),
     (5, 5, 0.4, 1.0, 1, False), (8, 4, 0.3, 1.0, 1, True)],
)
def test_matches_sklearn_on_blobs(dims, k, spread, bandwidth, min_bin_freq, cluster_all):
    x = blobs(500, dims, k, spread, seed=dims * 10 + k)
    want = sklearn_labels(x, bandwidth, min_bin_freq=min_bin_freq, cluster_all=cluster_all)
    got = mean_shift(torch.from_numpy(x), None, bandwidth, min_bin_freq=min_bin_freq, cluster_all=cluster_all)
    assert adjusted_rand_score(want, got.labels.numpy()) == 1.0
    # We keep scikit-learn's centre order, so even the numbering matches.
    np.testing.assert_array_equal(got.labels.numpy(), want)


def _kitti_things():
    """The real SemanticKITTI scan's car and person points: xyz, instance ids."""
    raw = np.fromfile(realdata_path("spvnas/assets/000000.bin"), dtype=np.float32).reshape(-1, 4)
    label = np.fromfile(realdata_path("spvnas/assets/000000.label"), dtype=np.uint32)
    keep = np.isin(label & 0xFFFF, [10, 252, 30, 254])  # car, moving-car, person, moving-person
    # Raw instance ids repeat across classes: key instances by (raw class, id). Id 0 = no instance.
    instance = np.where(label[keep] >> 16 > 0, label[keep].astype(np.int64), 0)
    return raw[keep, :3].astype(np.float64), instance


@pytest.mark.parametrize("bandwidth, cluster_all", [(1.2, True), (2.5, False)])
def test_real_scan_thing_points_match_sklearn(bandwidth, cluster_all):
    xyz, _ = _kitti_things()
    assert xyz.shape[0] == 1695  # MANIFEST.md: 544 + 990 car, 23 + 138 person points
    want = sklearn_labels(xyz, bandwidth, cluster_all=cluster_all)
    got = mean_shift(torch.from_numpy(xyz), None, bandwidth, cluster_all=cluster_all)
    assert adjusted_rand_score(want, got.labels.numpy()) == 1.0
    np.testing.assert_array_equal(got.labels.numpy(), want)


def test_real_scan_shifted_to_box_centres_recovers_instances():
    """Points moved (almost) to their instance's box centre -- what a perfect offset head gives --
    cluster into exactly the ground-truth instances (12 on this scan), as in scikit-learn. The 3
    person points without an instance id stay put and join the person 0.2 m away."""
    xyz, inst = _kitti_things()
    shifted = xyz.copy()
    for i in np.unique(inst[inst > 0]):
        rows = inst == i
        shifted[rows] = (xyz[rows].min(0) + xyz[rows].max(0)) / 2
    shifted += np.random.default_rng(0).normal(0.0, 0.05, xyz.shape)
    want = sklearn_labels(shifted, 1.2)
    got = mean_shift(torch.from_numpy(shifted), None, 1.2).labels.numpy()
    np.testing.assert_array_equal(got, want)
    annotated = inst > 0
    assert len(np.unique(inst[annotated])) == 12
    assert adjusted_rand_score(inst[annotated], got[annotated]) == 1.0


def test_batched_call_equals_per_sample_sklearn():
    """One call over an interleaved 3-sample batch (bandwidths 1.2 / 2.5 / 0.8) equals three
    scikit-learn fits; labels are offset so they are unique across the batch."""
    xs = [blobs(250 + 50 * b, 3, 3 + b, 0.7, seed=40 + b) for b in range(3)]
    bws = [1.2, 2.5, 0.8]
    x = np.concatenate(xs)
    batch = np.concatenate([np.full(len(xi), b) for b, xi in enumerate(xs)])
    perm = np.random.default_rng(3).permutation(len(x))
    out = mean_shift(torch.from_numpy(x[perm]), torch.from_numpy(batch[perm]), bws)
    labels = np.empty(len(x), dtype=np.int64)
    labels[perm] = out.labels.numpy()
    first = out.first_center(3).numpy()
    for b, xi in enumerate(xs):
        # scikit-learn sees the sample's points in the order they appear in the batch.
        rows_in_batch_order = perm[np.flatnonzero(batch[perm] == b)]
        want = sklearn_labels(x[rows_in_batch_order], bws[b])
        got = labels[rows_in_batch_order] - first[b]
        np.testing.assert_array_equal(got, want)
        assert (out.center_batch.numpy()[labels[rows_in_batch_order]] == b).all()


@pytest.mark.parametrize("case", range(6))
def test_matches_reference(case):
    args = list(sample_inputs("cpu"))[case]
    got = mean_shift(args[0], **as_args(args))
    want = mean_shift_reference(args[0], **as_args(args))
    assert torch.equal(got.labels, want[0])
    torch.testing.assert_close(got.centers, want[1], rtol=0, atol=1e-9)
    assert torch.equal(got.center_batch, want[2])
    assert got.centers.dtype == args[0].dtype


def test_edge_cases():
    one = mean_shift(torch.tensor([[1.0, 2.0, 3.0]]), None, 1.2)
    assert one.labels.tolist() == [0] and one.centers.tolist() == [[1.0, 2.0, 3.0]]
    same = torch.full((1000, 3), -4.25, dtype=torch.float64)
    out = mean_shift(same, None, 1.2)
    assert out.centers.shape == (1, 3) and (out.labels == 0).all()
    torch.testing.assert_close(out.centers[0], same[0])
    np.testing.assert_array_equal(out.labels.numpy(), sklearn_labels(same.numpy(), 1.2))
    empty = mean_shift(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), [1.2, 2.5])
    assert empty.labels.shape == (0,) and empty.centers.shape == (0, 3) and empty.center_batch.shape == (0,)
    # Every point in a bin of its own: scikit-learn seeds from the points themselves. Here that
    # matters: the bin seed at 1.0 would reach both points and merge them, the points do not.
    two = np.array([[0.0], [1.4]])
    with pytest.warns(UserWarning, match="Binning data failed"):  # scikit-learn says it falls back
        want = sklearn_labels(two, 1.0)
    assert len(set(want)) == 2
    np.testing.assert_array_equal(mean_shift(torch.from_numpy(two), None, 1.0).labels.numpy(), want)
    # No bin reaches min_bin_freq: scikit-learn raises; we return no centre and -1 everywhere.
    none = mean_shift(torch.from_numpy(blobs(50, 3, 2, 0.5, seed=5)), None, 1.0, min_bin_freq=1000)
    assert none.centers.shape == (0, 3) and (none.labels == -1).all()
    with pytest.raises(ValueError):
        sklearn_labels(blobs(50, 3, 2, 0.5, seed=5), 1.0, min_bin_freq=1000)


def test_float32_points_cluster_like_their_float64_copy():
    x = blobs(400, 3, 6, 0.6, seed=7).astype(np.float32)
    got = mean_shift(torch.from_numpy(x), None, 1.2)
    np.testing.assert_array_equal(got.labels.numpy(), sklearn_labels(x.astype(np.float64), 1.2))
    assert got.centers.dtype == torch.float32


@pytest.mark.parametrize("name, make, match", HOSTILE_CASES, ids=[c[0] for c in HOSTILE_CASES])
def test_hostile_inputs(name, make, match):
    args = make("cpu")
    if match is not None:
        with pytest.raises(ValueError, match=match):
            torch.ops.m3net.mean_shift.default(*args)
        return
    labels, centers, center_batch = torch.ops.m3net.mean_shift.default(*args)
    n, d = args[0].shape
    assert labels.shape == (n,) and labels.dtype == torch.long
    assert centers.shape[1] == d and centers.shape[0] == center_batch.shape[0]
    assert ((labels >= -1) & (labels < centers.shape[0])).all()
    assert torch.isfinite(centers).all()
    if n and centers.shape[0]:
        assigned = labels >= 0
        assert torch.equal(center_batch[labels[assigned]], args[1][assigned]), "a point joined another sample's centre"


def test_wrapper_errors():
    x = torch.rand(10, 3)
    with pytest.raises(ValueError, match="one bandwidth per sample"):
        mean_shift(x, None, [1.0, 2.0])
    with pytest.raises(ValueError, match="bandwidth"):
        mean_shift(x, None, -1.0)
    # The other point ops' argument order (points, batch, ...): a bandwidth where the batch goes is
    # refused by name, not read as sample indices.
    with pytest.raises(TypeError, match=r"mean_shift\(points, batch, bandwidth\): `batch` must be an int64 tensor"):
        mean_shift(x, [1.0, 2.0], torch.zeros(10, dtype=torch.long))
    with pytest.raises(TypeError, match="bandwidth"):
        mean_shift(x, 1.2)


def test_opcheck():
    for case in sample_inputs("cpu"):
        torch.library.opcheck(torch.ops.m3net.mean_shift.default, case)


# torch.compile's own machinery (dynamo) touches torch.jit.script_method on torch 2.13, which warns.
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
def test_torch_compile_smoke():
    x = torch.from_numpy(blobs(300, 3, 3, 0.5, seed=9))
    batch = torch.zeros(300, dtype=torch.long)
    bw = torch.tensor([1.2], dtype=torch.float64)

    def cluster(p):
        labels, centers, _ = torch.ops.m3net.mean_shift.default(p, batch, bw, 1, True, 300)
        return labels, centers.sum(0)

    compiled = torch.compile(cluster, fullgraph=True, dynamic=True)
    for got, want in zip(compiled(x), cluster(x)):
        torch.testing.assert_close(got, want)


@CUDA
def test_cuda_matches_cpu():
    for case in sample_inputs("cpu"):
        cpu = torch.ops.m3net.mean_shift.default(*case)
        gpu_case = tuple(a.cuda() if isinstance(a, torch.Tensor) else a for a in case)
        gpu = torch.ops.m3net.mean_shift.default(*gpu_case)
        assert torch.equal(gpu[0].cpu(), cpu[0]) and torch.equal(gpu[2].cpu(), cpu[2])
        torch.testing.assert_close(gpu[1].cpu(), cpu[1], rtol=0, atol=1e-9)
        torch.library.opcheck(torch.ops.m3net.mean_shift.default, gpu_case)
    xyz, _ = _kitti_things()
    cpu = mean_shift(torch.from_numpy(xyz), None, 1.2)
    gpu = mean_shift(torch.from_numpy(xyz).cuda(), None, 1.2)
    assert torch.equal(gpu.labels.cpu(), cpu.labels)
    for name, make, match in HOSTILE_CASES:
        if match is not None:
            with pytest.raises(ValueError, match=match):
                torch.ops.m3net.mean_shift.default(*make("cuda"))
        else:
            got = torch.ops.m3net.mean_shift.default(*make("cuda"))
            want = torch.ops.m3net.mean_shift.default(*make("cpu"))
            assert torch.equal(got[0].cpu(), want[0]), name
