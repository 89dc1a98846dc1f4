"""Feature-space alignment: L_cma / L_v2p against hand-computed values, the domain-aware module's
stacking, gating, softmax, shapes and gradients, the projection head, and the PCA / t-SNE plots."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import m3net  # noqa: F401
from m3net.data.cameras import PixelPairs
from m3net.losses.feature_alignment import (
    FeatureAlignmentLoss,
    build_feature_alignment_loss,
    cosine_alignment_loss,
    paired_features,
)
from m3net.models.domain_aware import (
    DomainAwareFusion,
    ProjectionHead,
    build_domain_aware,
    build_projection_head,
    stack_dataset_features,
)
from m3net.viz.embedding import FeaturePanel, embed_2d, plot_feature_embeddings

SQRT_HALF = math.sqrt(0.5)


def test_cosine_loss_hand_computed():
    a = torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 4.0]], requires_grad=True)
    b = torch.tensor([[1.0, 1.0], [0.0, -1.0], [6.0, 8.0]])
    loss = cosine_alignment_loss(a, b)  # cos = 1/sqrt(2), -1, 1
    assert loss.item() == pytest.approx(((1 - SQRT_HALF) + 2 + 0) / 3, abs=1e-6)
    loss.backward()
    assert a.grad[2].abs().max() < 1e-6 and a.grad[0].abs().max() > 0.1  # aligned rows get no gradient
    empty = cosine_alignment_loss(torch.zeros(0, 4, requires_grad=True), torch.zeros(0, 4))
    assert empty.item() == 0.0 and empty.requires_grad
    with pytest.raises(ValueError, match="one shape"):
        cosine_alignment_loss(torch.zeros(3, 2), torch.zeros(3, 4))


def tiny_alignment_inputs():
    """One 2x2 camera whose 2x2 map is sampled exactly at pixel centres; 3 points in 2 voxels."""
    maps = torch.tensor([[[1.0, 0.0], [0.0, 2.0]], [[0.0, 1.0], [0.0, 2.0]]]).unsqueeze(0)  # [1, c=2, 2, 2]
    pairs = PixelPairs(torch.tensor([0, 1, 2]), torch.tensor([0, 0, 0]), torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]))
    image_hw = torch.tensor([[2, 2]])
    point2voxel = torch.tensor([0, 0, 1])
    point_feats = torch.tensor([[1.0, 0.0], [-1.0, -1.0], [5.0, 5.0]], requires_grad=True)  # voxel 2 has no pair
    return maps, pairs, image_hw, point2voxel, point_feats


def test_alignment_losses_hand_computed():
    maps, pairs, image_hw, point2voxel, point_feats = tiny_alignment_inputs()
    # Pixels: (1, 0), (0, 1), (2, 2). Voxel 0 target = mean of the first two = (0.5, 0.5).
    image_side, point_side = paired_features(maps, point_feats, point2voxel, pairs, image_hw, "voxel")
    torch.testing.assert_close(image_side, torch.tensor([[0.5, 0.5], [2.0, 2.0]]))
    torch.testing.assert_close(point_side, point_feats[:2])
    voxel = FeatureAlignmentLoss({"cma": 1.0})
    total, parts = voxel(point_feats, point2voxel, pairs, image_hw, image_maps=maps)
    assert parts["cma"].item() == pytest.approx(((1 - SQRT_HALF) + 2) / 2, abs=1e-6)  # cos 1/sqrt2, -1
    pair = FeatureAlignmentLoss({"cma": 1.0}, level="pair")
    assert pair(point_feats, point2voxel, pairs, image_hw, image_maps=maps)[1]["cma"].item() == pytest.approx(1.0)  # cos 1, 0, -1
    # Weighted sum with L_v2p on fused maps = -maps: voxel cos -1/sqrt2 and 1.
    weighted = FeatureAlignmentLoss({"cma": 2.0, "v2p": 0.5})
    total, parts = weighted(point_feats, point2voxel, pairs, image_hw, image_maps=maps, fused_maps=-maps)
    assert parts["v2p"].item() == pytest.approx((1 + SQRT_HALF) / 2, abs=1e-6)
    assert total.item() == pytest.approx(2 * ((1 - SQRT_HALF) + 2) / 2 + 0.5 * (1 + SQRT_HALF) / 2, abs=1e-6)
    total.backward()
    assert point_feats.grad[2].abs().max() == 0 and point_feats.grad[:2].abs().max() > 0
    assert not parts["cma"].requires_grad  # logged terms are detached


def test_v2p_gradient_reaches_the_fused_maps_and_no_pairs_is_zero():
    maps, pairs, image_hw, point2voxel, point_feats = tiny_alignment_inputs()
    fused = maps.clone().requires_grad_(True)
    total, _ = FeatureAlignmentLoss({"v2p": 1.0})(point_feats, point2voxel, pairs, image_hw, fused_maps=fused)
    total.backward()
    assert fused.grad.abs().sum() > 0
    none = PixelPairs(torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long), torch.zeros(0, 2))
    total, parts = FeatureAlignmentLoss({"cma": 1.0})(point_feats, point2voxel, none, image_hw, image_maps=maps)
    assert total.item() == 0.0 and parts["cma"].item() == 0.0


def test_loss_config_and_errors():
    from m3net.config import load_config

    cfg = load_config("quickstart")
    loss = build_feature_alignment_loss(cfg.feature_alignment)
    assert loss.weights == {"cma": 1.0, "v2p": 1.0} and loss.level == "voxel"
    with pytest.raises(ValueError, match="unknown feature-alignment term"):
        FeatureAlignmentLoss({"v2t": 1.0})
    with pytest.raises(ValueError, match="level"):
        FeatureAlignmentLoss({"cma": 1.0}, level="scan")
    maps, pairs, image_hw, point2voxel, point_feats = tiny_alignment_inputs()
    with pytest.raises(ValueError, match="projection.channels"):
        paired_features(maps, point_feats[:, :1], point2voxel, pairs, image_hw)


def test_stack_dataset_features_hand_computed():
    feats = torch.tensor([1.0, 3.0, 10.0]).view(3, 1, 1, 1)
    domain = torch.tensor([0, 0, 2])
    mean = stack_dataset_features(feats, domain, 3, "mean").view(3, 3)
    assert mean.tolist() == [[1, 0, 10], [3, 0, 10], [2, 0, 10]]  # dataset 1 absent: zeros
    zeros = stack_dataset_features(feats, domain, 3, "zeros").view(3, 3)
    assert zeros.tolist() == [[1, 0, 0], [3, 0, 0], [0, 0, 10]]
    with pytest.raises(ValueError, match=r"camera_domain must lie in \[0, 2\)"):
        stack_dataset_features(feats, domain, 2)
    with pytest.raises(ValueError, match="other_datasets"):
        stack_dataset_features(feats, domain, 3, "random")


def _constant_gate(module: DomainAwareFusion, value: float) -> None:
    """Make the GAP->MLP branch output ``value`` everywhere (last layer weight 0, bias value)."""
    with torch.no_grad():
        module.gate[-1].weight.zero_()
        module.gate[-1].bias.fill_(value)


@pytest.mark.parametrize("other", ["mean", "zeros"])
def test_domain_aware_gating_follows_the_equations(other):
    torch.manual_seed(0)
    module = DomainAwareFusion(channels=4, num_datasets=3, other_datasets=other, reduction=2)
    feats = torch.randn(5, 4, 6, 7)
    domain = torch.tensor([0, 2, 2, 0, 0])
    stacked = stack_dataset_features(feats, domain, 3, other)
    _constant_gate(module, 0.0)  # F_m = 0 -> sigmoid 1/2 -> F_vf = MLP(1.5 F~_v)
    torch.testing.assert_close(module(feats, domain), module.out(1.5 * stacked))
    _constant_gate(module, 1e4)  # F_m = 1e4 * softmax > 0 large -> sigmoid 1 -> MLP(2 F~_v)
    torch.testing.assert_close(module(feats, domain), module.out(2.0 * stacked), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("over", ["channels", "datasets"])
def test_domain_aware_softmax_normalisation(over):
    torch.manual_seed(1)
    module = DomainAwareFusion(channels=3, num_datasets=2, softmax_over=over)
    _constant_gate(module, 1.0)  # F_m = softmax(MLP(GAP)) alone
    stacked = stack_dataset_features(torch.randn(4, 3, 5, 5), torch.tensor([0, 1, 1, 0]), 2)
    weights = module.modulation(stacked)  # [Kt, c_v = 6]
    sums = weights.sum(1) if over == "channels" else weights.view(4, 2, 3).sum(1)
    torch.testing.assert_close(sums, torch.ones_like(sums))
    assert (weights > 0).all()


def test_domain_aware_shapes_and_gradients():
    torch.manual_seed(2)
    module = DomainAwareFusion(channels=8, num_datasets=3, hidden=16, feature_hw=(4, 6))
    feats = torch.randn(7, 8, 16, 24, requires_grad=True)
    domain = torch.tensor([0, 1, 1, 1, 1, 1, 1])  # dataset 2 absent from this batch
    out = module(feats, domain)
    assert out.shape == (7, 8, 4, 6)
    (out ** 2).sum().backward()
    for name, param in module.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name
    assert feats.grad.abs().sum() > 0
    assert module(feats.detach().half(), domain).dtype == torch.float32  # fp16 cached features
    with pytest.raises(ValueError, match="c=8"):
        module(torch.randn(2, 5, 4, 4), torch.tensor([0, 1]))


def test_residual_output_starts_as_the_cameras_own_features():
    torch.manual_seed(3)
    feats = torch.randn(5, 4, 6, 8)
    domain = torch.tensor([0, 2, 2, 1, 0])
    residual = DomainAwareFusion(channels=4, num_datasets=3, hidden=6, output="residual")
    # F_vf = F~_v's own-dataset slot at initialisation, whatever the other slots hold
    torch.testing.assert_close(residual(feats, domain), feats, rtol=0, atol=0)
    pooled = DomainAwareFusion(channels=4, num_datasets=3, feature_hw=(3, 4), output="residual")
    torch.testing.assert_close(pooled(feats, domain), torch.nn.functional.adaptive_avg_pool2d(feats, (3, 4)))
    # the paper's output with the same weights except the zeroed last layer is MLP(...) alone, not F_v
    literal = DomainAwareFusion(channels=4, num_datasets=3, hidden=6, output="mlp")
    literal.load_state_dict(residual.state_dict())
    torch.testing.assert_close(literal(feats, domain), torch.zeros_like(feats))
    with torch.no_grad():  # once the correction is non-zero, residual = F_v + the literal module's output
        residual.out[-1].weight.normal_()
        residual.out[-1].bias.normal_()
    literal.load_state_dict(residual.state_dict())
    torch.testing.assert_close(residual(feats, domain), feats + literal(feats, domain))
    with pytest.raises(ValueError, match="output must be one of"):
        DomainAwareFusion(channels=4, num_datasets=3, output="identity")


def test_residual_output_gradients():
    torch.manual_seed(4)
    module = DomainAwareFusion(channels=4, num_datasets=2, hidden=8, output="residual")
    feats = torch.randn(3, 4, 5, 5, requires_grad=True)
    domain = torch.tensor([0, 1, 1])
    target = torch.randn(3, 4, 5, 5)
    loss = (module(feats, domain) - target).pow(2).sum()
    loss.backward()
    grads = {name: p.grad for name, p in module.named_parameters()}
    # at initialisation only the zeroed last layer learns; the rest sits behind its zero weight
    assert grads["out.2.weight"].abs().sum() > 0 and grads["out.2.bias"].abs().sum() > 0
    for name, grad in grads.items():
        if not name.startswith("out.2."):
            assert grad is not None and grad.abs().sum() == 0, name
    torch.testing.assert_close(feats.grad, 2 * (feats - target))  # the identity path carries the image side
    with torch.no_grad():  # one step on the last layer opens the path to every other parameter
        for p in module.parameters():
            p -= 0.1 * p.grad
    module.zero_grad()
    (module(feats, domain) - target).pow(2).sum().backward()
    for name, p in module.named_parameters():
        assert p.grad.abs().sum() > 0, name


def test_builders_from_config():
    from m3net.config import load_config

    cfg = load_config("quickstart").feature_alignment
    head = build_projection_head(cfg.projection, in_channels=32, image_channels=256)
    assert isinstance(head, ProjectionHead) and head(torch.randn(10, 32)).shape == (10, 256)
    assert isinstance(head.net, torch.nn.Linear)  # the release's Linear(backbone -> c)
    mlp = ProjectionHead(32, 64, hidden=48)
    assert mlp(torch.randn(3, 32)).shape == (3, 64)
    fusion = build_domain_aware(cfg.domain_aware, channels=256, num_datasets=3)
    assert fusion.other_datasets == "mean" and fusion.softmax_over == "channels" and fusion.feature_hw is None
    assert fusion.gate[0].in_features == 768  # c_v = S * c
    assert fusion.output == "mlp"  # base.yaml keeps the paper's eq. fea-forward2
    for preset in ("m3net-df", "m3net", "m3net-full-panoptic", "quickstart-df", "quickstart-m3net"):
        section = load_config(preset).feature_alignment.domain_aware
        assert build_domain_aware(section, channels=8, num_datasets=3).output == "mlp", preset
    chosen = load_config("m3net-df", ["feature_alignment.domain_aware.output=residual"]).feature_alignment.domain_aware
    assert build_domain_aware(chosen, channels=8, num_datasets=3).output == "residual"
    with pytest.raises(Exception, match="expects one of mlp, residual"):
        load_config("m3net-df", ["feature_alignment.domain_aware.output=identity"])


def test_embed_2d_pca_and_tsne():
    rng = np.random.default_rng(0)
    t = rng.uniform(-5, 5, 200)
    direction = rng.standard_normal(16)
    x = np.outer(t, direction / np.linalg.norm(direction)) + 0.01 * rng.standard_normal((200, 16))
    xy = embed_2d(x, "pca")
    assert xy.shape == (200, 2) and abs(np.corrcoef(xy[:, 0], t)[0, 1]) > 0.999
    clusters = np.concatenate([rng.normal(0, 1, (40, 8)), rng.normal(12, 1, (40, 8))])
    emb = embed_2d(clusters, "tsne", seed=0, perplexity=20, tsne_iters=300)
    a, b = emb[:40], emb[40:]
    gap = np.linalg.norm(a.mean(0) - b.mean(0))
    assert gap > 3 * max(a.std(0).max(), b.std(0).max())
    with pytest.raises(ValueError, match="method"):
        embed_2d(x, "umap")
    with pytest.raises(ValueError, match="NaN"):
        embed_2d(np.full((3, 2), np.nan))


def test_plot_writes_a_png(tmp_path):
    rng = np.random.default_rng(1)
    dataset = rng.integers(0, 3, 300)
    feats = rng.standard_normal((300, 12)) + dataset[:, None] * 3.0
    names = ["semantickitti", "nuscenes", "waymo"]
    path = plot_feature_embeddings([FeaturePanel("a", feats, dataset, names), FeaturePanel("b", -feats, dataset, names)],
                                   tmp_path / "f.png")
    from PIL import Image

    with Image.open(path) as img:
        assert img.format == "PNG" and img.size[0] > 2 * img.size[1] * 0.8
        pixels = np.asarray(img.convert("RGB")).reshape(-1, 3).astype(int)
    r, g, b = pixels.T
    red, green = ((r > g + 60) & (r > b + 60)).sum(), ((g > r + 40) & (g > b + 20)).sum()
    assert red > 200 and green > 200  # SemanticKITTI red and Waymo green points were drawn


def test_feature_panels_from_a_model_and_the_command(tmp_path, capsys):
    """`m3net-viz pca --config ...`: an untrained model on SYNTHETIC batches with cameras."""
    import re

    from PIL import Image

    from m3net.cli.viz import embedding_main as main
    from tests.conftest import tiny_run_overrides

    overrides = tiny_run_overrides(tmp_path / "synth", num_train=1, half_extent=20.0, voxel=0.4, max_points=6000)
    out = tmp_path / "features.png"
    assert main(["--config", "quickstart", *overrides, "--out", str(out), "--batches", "1", "--max-per-dataset", "50"]) == 0
    counts = [int(n) for n in re.findall(r"(?:semantickitti|nuscenes|waymo) (\d+)", capsys.readouterr().out)]
    assert len(counts) == 3 and sum(counts) > 0 and max(counts) <= 50
    with Image.open(out) as img:
        assert img.format == "PNG" and img.size[0] > img.size[1]
    assert main(["--out", str(out)]) == 2  # neither a run nor --config


def test_one_alignment_step_end_to_end(tmp_path):
    """SYNTHETIC batch with cameras -> backbone -> projection head; RGB-patch maps -> domain-aware
    module; L_cma + L_v2p backpropagate into the backbone, the head and the module."""
    from m3net.data.cameras import CameraLoader, CameraOptions, point_pixel_pairs
    from m3net.data.collate import collate_samples
    from m3net.data.datasets import build_dataset
    from m3net.data.labels import UnifiedLabelSpace
    from m3net.data.sampler import DomainSpec, JointDataset
    from m3net.data.synthetic import generate
    from m3net.data.transforms import build_transforms
    from m3net.models import build_model
    from m3net.viz.embedding import rgb_patch_features

    names = ["semantickitti", "nuscenes"]
    generate(tmp_path, datasets=names, num_train=1, num_val=0, seed=4)
    space = UnifiedLabelSpace(names)
    aug = {"rotate_z": {"enabled": True, "p": 1.0}, "flip": {"enabled": True}}
    domains = [DomainSpec(n, build_dataset(n, tmp_path / n, "train"), build_transforms(aug, None, None, max_points=6000),
                          (0.3, 0.3, 0.3), np.asarray(space.dataset_to_unified[n])) for n in names]
    joint = JointDataset(domains, ["x", "y", "z", "intensity"], cameras=CameraLoader(CameraOptions(input_hw=(48, 96))))
    batch = collate_samples([joint[(0, 0, 1)], joint[(1, 0, 2)]])
    model_cfg = {"backbone": {"name": "point_mlp", "in_channels": 4, "channels": [16, 16]}, "norm": {"type": "decoupled"}}
    model = build_model(model_cfg, torch.as_tensor(np.stack([space.class_mask(n) for n in names])))
    head = ProjectionHead(model.backbone.out_channels, 3)
    fusion = DomainAwareFusion(channels=3, num_datasets=2)
    x, point2voxel = model.make_sparse_input(batch)
    point_feats = head(model.backbone(x).feats)
    maps = rgb_patch_features(batch.images, cell=4)  # [Kt, 3, 12, 24] stand-in for an encoder's maps
    pairs = point_pixel_pairs(batch, 1.0)
    assert pairs.point_index.numel() > 500 and set(batch.camera_domain[pairs.camera_index].tolist()) == {0, 1}
    total, parts = FeatureAlignmentLoss({"cma": 1.0, "v2p": 1.0})(
        point_feats, point2voxel, pairs, batch.image_hw, image_maps=maps, fused_maps=fusion(maps, batch.camera_domain))
    assert set(parts) == {"cma", "v2p"} and 0.0 < float(parts["cma"]) < 2.0 and torch.isfinite(total)
    total.backward()
    for module in (model.backbone, head, fusion):
        grads = [p.grad for p in module.parameters()]
        assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0
