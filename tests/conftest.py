"""Shared test fixtures: devices to run on, skip markers, and the real-data fixtures shipped in tests/data."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

# Real sensor data (KITTI, SemanticKITTI, nuScenes, Waymo), trimmed, with provenance and licences
# in tests/data/README.md. It is part of the repository, so a missing file is a broken checkout.
REALDATA = Path(__file__).resolve().parent / "data" / "realdata"

# Optional hardware skips visibly (reason shown by ``pytest -rs``); real data never skips.
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
DEVICES = ["cpu", pytest.param("cuda", marks=CUDA)]


def realdata_path(relative: str) -> Path:
    """The shipped real-data fixture ``tests/data/realdata/<relative>``; fails the test if it is absent.

    ``relative`` is the path inside the real-data collection (``spvnas/assets/000000.bin`` ...),
    the same names as in tests/data/README.md.
    """
    if Path(relative).is_absolute() or ".." in Path(relative).parts:
        raise ValueError(f"realdata_path takes a path inside tests/data/realdata, got {relative!r}")
    path = REALDATA / relative
    if not path.exists():
        pytest.fail(f"real-data fixture {relative!r} is missing: expected {path} (shipped with the repository; "
                    "see tests/data/README.md for what belongs there)", pytrace=False)
    return path


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    return request.param


def package_root() -> Path:
    """The folder the running interpreter imports ``m3net`` from (the checkout's ``python/`` for an
    editable install, site-packages for a regular one): child processes get it first on their path,
    so they run the same package as the test, with its compiled extension."""
    import m3net

    return Path(m3net.__file__).resolve().parents[1]


def tiny_run_overrides(root: Path, *, num_train: int, half_extent: float, voxel: float, max_points: int,
                       extra: tuple[str, ...] = ()) -> list[str]:
    """Config overrides for tiny, fast training runs on a tiny synthetic benchmark generated in `root`
    (generated here, once). nuScenes gets twice the voxel size, as in the paper's 1:2:1 ratio."""
    from m3net.config import load_config
    from m3net.engine.data_roots import ensure_synthetic_data

    e = half_extent
    overrides = [
        f"data.synthetic.root={root}",
        f"data.synthetic.num_train={num_train}",
        "data.synthetic.num_val=1",
        "data.num_workers=0",
        f"data.voxel_size={{semantickitti: {voxel}, nuscenes: {2 * voxel}, waymo: {voxel}}}",
        f"data.point_range.semantickitti=[-{e}, -{e}, -4, {e}, {e}, 2]",
        f"data.point_range.nuscenes=[-{e}, -{e}, -5, {e}, {e}, 3]",
        f"data.point_range.waymo=[-{e}, -{e}, -4, {e}, {e}, 4]",
        f"data.max_points={max_points}",
        "data.eval_max_scans=1",
        "model.backbone.channels=[8, 8, 8, 8, 8, 8, 8, 8]",
        "model.backbone.layers=[1, 1, 1, 1, 1, 1, 1, 1]",
        *extra,
        "train.batch_size=2",
        "train.epochs=1",
        "train.iters_per_epoch=2",
        "train.eval_interval=0",
        "experiment.progress_bar=false",
        "experiment.tensorboard=false",
    ]
    cfg = load_config("quickstart", overrides)
    ensure_synthetic_data(cfg.data, cfg.data.datasets, log=lambda m: None)
    return overrides


def training_step_record(model: torch.nn.Module, out: torch.Tensor, **extra_grads: torch.Tensor) -> tuple:
    """``(output, gradients, buffers)`` of one step whose backward has run (for comparing two runs)."""
    grads = {n: p.grad.clone() for n, p in model.named_parameters()}
    grads.update({name: t.grad.clone() for name, t in extra_grads.items()})
    return out.detach(), grads, {n: b.clone() for n, b in model.named_buffers()}


def assert_same_training_step(first: tuple, second: tuple) -> None:
    """Two :func:`training_step_record` results agree: output, every gradient, every buffer (the
    running statistics updated exactly once), and some norm counted the step."""
    (out0, grads0, stats0), (out1, grads1, stats1) = first, second
    torch.testing.assert_close(out1, out0, rtol=0, atol=1e-10)
    for name in grads0:
        torch.testing.assert_close(grads1[name], grads0[name], rtol=1e-8, atol=1e-10, msg=name)
    for name in stats0:
        torch.testing.assert_close(stats1[name], stats0[name], rtol=0, atol=1e-12, msg=name)
    assert any("num_batches_tracked" in n and int(b.sum()) > 0 for n, b in stats1.items())


def randomise_norm_statistics(module: torch.nn.Module, seed: int = 0) -> None:
    """Random running statistics and affine parameters in every norm (eval-mode tests then see
    datasets' statistics differ)."""
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if hasattr(m, "running_mean") and m.running_mean is not None:
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g, dtype=m.running_mean.dtype))
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g, dtype=m.running_var.dtype) + 0.5)
            with torch.no_grad():
                m.weight.copy_(torch.rand(m.weight.shape, generator=g, dtype=m.weight.dtype) + 0.5)
                m.bias.copy_(torch.randn(m.bias.shape, generator=g, dtype=m.bias.dtype))


def train_preset_two_iterations(preset: str, synthetic_root: Path, output_dir: Path, extra: tuple[str, ...],
                                backbone_type: type) -> list[str]:
    """Train ``preset`` for the two iterations of :func:`tiny_run_overrides` (a coarse, small
    benchmark): its backbone is a ``backbone_type``, both steps ran and the validation scored.
    Returns the names of the weights that changed."""
    from m3net.config import load_config
    from m3net.engine import Trainer

    overrides = tiny_run_overrides(synthetic_root, num_train=2, half_extent=15, voxel=0.5, max_points=3000, extra=extra)
    trainer = Trainer(load_config(preset, overrides + [f"experiment.output_dir={output_dir}"]))
    before = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
    final = trainer.train()
    after = trainer.model.state_dict()
    assert isinstance(trainer.model.backbone, backbone_type) and trainer.global_step == 2
    assert torch.isfinite(torch.tensor(float(final["mean_mIoU"])))
    return [k for k in before if k.endswith("weight") and not torch.equal(before[k], after[k])]


@pytest.fixture(scope="session")
def tiny_overrides(tmp_path_factory) -> list[str]:
    """Overrides for tiny, fast runs on a tiny synthetic benchmark (generated once per session)."""
    return tiny_run_overrides(tmp_path_factory.mktemp("synthetic"), num_train=3, half_extent=15, voxel=0.5,
                              max_points=4000)


@pytest.fixture(scope="session")
def tiny_run(tiny_overrides, tmp_path_factory) -> Path:
    """The folder of one finished 2-iteration run, shared by the tests (copy it before changing it).

    A point-MLP backbone: evaluating all points of the validation scans takes ~1 s instead of ~30 s
    with MinkUNet on a loaded 2-core machine (MinkUNet runs are tested in test_train.py)."""
    from m3net.config import load_config
    from m3net.engine import Trainer

    overrides = ["model.backbone.name=point_mlp", "model.backbone.channels=[16, 16]",
                 f"experiment.output_dir={tmp_path_factory.mktemp('runs')}"]
    trainer = Trainer(load_config("quickstart", tiny_overrides + overrides))
    trainer.train()
    return trainer.run_dir


def hand_infonce(logits, labels, groups, masks) -> float:
    """Class-wise InfoNCE written out (the test oracle of L_p2t / L_v2t): per (dataset, class) present,
    -log(sum_k e^{l_kq} / sum_k sum_{q' in C_d} e^{l_kq'}), summed over the present pairs (the paper's sum_q)."""
    import math

    terms = []
    for g, q in sorted({(g, q) for g, q in zip(groups, labels) if q >= 0}):
        rows = [k for k in range(len(labels)) if labels[k] == q and groups[k] == g]
        allowed = [c for c in range(masks.shape[1]) if masks[g, c]]
        num = sum(math.exp(logits[k][q]) for k in rows)
        den = sum(math.exp(logits[k][c]) for k in rows for c in allowed)
        terms.append(-math.log(num / den))
    return sum(terms)


def two_sample_batch(n: int = 40, seed: int = 0):
    """A random :class:`~m3net.data.collate.PointBatch` of two samples (domains 0 and 1, 0.5 m voxels,
    3 classes): for models built with two datasets' class masks."""
    import torch

    from m3net.data.collate import PointBatch

    g = torch.Generator().manual_seed(seed)
    coord = torch.rand(n, 3, generator=g) * 4
    batch = torch.cat([torch.zeros(n // 2, dtype=torch.long), torch.ones(n - n // 2, dtype=torch.long)])
    return PointBatch(coord=coord, feat=torch.cat([coord, torch.rand(n, 1, generator=g)], 1), batch=batch,
                      offsets=torch.tensor([0, n // 2, n]), domain=torch.tensor([0, 1]),
                      voxel_size=torch.full((2, 3), 0.5, dtype=torch.float64),
                      segment=torch.randint(0, 3, (n,), generator=g))
