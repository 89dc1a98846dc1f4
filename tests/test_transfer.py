"""Transfer fine-tuning: label-budget split lists, model.init from an m3net checkpoint, a tiny finetune run."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from m3net.data.budgets import budget_fraction, budget_indices, budget_label


# -- label budgets ------------------------------------------------------------------------------

def _frames(sizes: dict[str, int]) -> tuple[list[str], list[str]]:
    names, groups = [], []
    for seq, n in sizes.items():
        names += [f"{seq}/{i:06d}" for i in range(n)]
        groups += [seq] * n
    return names, groups


def test_budget_parsing():
    assert budget_fraction("full") == 1.0 and budget_fraction("half") == 0.5
    assert budget_fraction("10%") == pytest.approx(0.1) and budget_fraction("1%") == pytest.approx(0.01)
    assert budget_fraction(0.25) == 0.25 and budget_label("10%") == "10pct" and budget_label("half") == "half"
    for bad in ("0%", "150%", "lots", -0.1, 0, 2.0):
        with pytest.raises(ValueError, match="label budget"):
            budget_fraction(bad)


def test_budget_lists_are_deterministic_and_stratified_by_sequence():
    sizes = {"00": 300, "01": 150, "02": 40, "03": 10}
    names, groups = _frames(sizes)
    n = len(names)
    for budget, f in (("1%", 0.01), ("10%", 0.1), ("half", 0.5)):
        a = budget_indices("semanticposs", names, groups, budget, seed=0)
        assert a == budget_indices("semanticposs", names, groups, budget, seed=0)  # deterministic
        assert len(a) == max(1, round(f * n)) and a == sorted(set(a))
        kept = {seq: sum(groups[i] == seq for i in a) for seq in sizes}
        for seq, size in sizes.items():  # every sequence keeps its share (within one frame)
            assert abs(kept[seq] - f * size * len(a) / (f * n)) <= 1.0, (budget, seq, kept)
        # Another seed picks other frames; the listing order of the frames does not matter.
        assert a != budget_indices("semanticposs", names, groups, budget, seed=1)
        order = np.random.default_rng(3).permutation(n)
        shuffled = budget_indices("semanticposs", [names[i] for i in order], [groups[i] for i in order], budget, seed=0)
        assert sorted(names[order[i]] for i in shuffled) == [names[i] for i in a]
    assert budget_indices("semanticposs", names, groups, "full") == list(range(n))
    # Different datasets with the same frame names get different lists.
    assert budget_indices("synlidar", names, groups, "10%") != budget_indices("semanticposs", names, groups, "10%")


def test_documented_val_splits(tmp_path):
    from m3net.data.datasets import build_dataset

    for seq in ("00", "05", "12"):
        d = tmp_path / "syn" / "sequences" / seq / "velodyne"
        d.mkdir(parents=True)
        (d / "000000.bin").write_bytes(np.zeros((1, 4), np.float32).tobytes())
    frames = lambda split: [f[1] for f in build_dataset("synlidar", tmp_path / "syn", split).frames]  # noqa: E731
    assert frames("val") == ["12"] and frames("train") == ["00", "05"] and frames("all") == ["00", "05", "12"]
    for seq in ("a", "b"):
        d = tmp_path / "daps" / seq / "clouds"
        d.mkdir(parents=True)
        (d / "000000.bin").write_bytes(np.zeros((1, 4), np.float32).tobytes())
    daps = lambda split: [f[1] for f in build_dataset("daps3d", tmp_path / "daps", split).frames]  # noqa: E731
    assert daps("val") == ["b"] and daps("train") == ["a"] and daps("all") == ["a", "b"]


# -- model.init ---------------------------------------------------------------------------------

def _model_and_setup(datasets, norm="decoupled", channels="[8, 8, 8, 8, 8, 8, 8, 8]", seed=0):
    from m3net.config import load_config
    from m3net.data.labels import UnifiedLabelSpace
    from m3net.models import build_model

    cfg = load_config("m3net-data", [f"data.datasets={list(datasets)}", f"model.norm.type={norm}",
                                     f"model.backbone.channels={channels}", "model.backbone.layers=[1, 1, 1, 1, 1, 1, 1, 1]"])
    space = UnifiedLabelSpace(datasets)
    masks = torch.from_numpy(np.stack([space.class_mask(n) for n in datasets]))
    torch.manual_seed(seed)
    model = build_model(cfg.model, masks, cfg=cfg, dataset_names=datasets, unified_names=space.names)
    with torch.no_grad():  # distinct BN rows per domain, so copying the wrong row would show
        for p_name, p in model.named_parameters():
            if p_name.endswith(("weight", "bias")) and p.dim() == 2 and p.shape[0] == len(datasets) and "head" not in p_name:
                p.add_(torch.randn_like(p))
    return cfg, space, model


def _save(tmp_path: Path, cfg, space, model, datasets) -> Path:
    from m3net.engine.checkpoint import save_checkpoint

    meta = {"names": list(datasets), "unified_names": list(space.names)}
    return save_checkpoint({"model": model.state_dict(), "meta": meta, "config": cfg.to_dict()}, tmp_path / "src.pt")


def test_init_copies_backbone_adds_domain_and_classes(tmp_path):
    from m3net.engine.transfer import initialise_from

    src_names = ["semantickitti", "nuscenes", "waymo"]
    cfg, space, src = _model_and_setup(src_names)
    ckpt = _save(tmp_path, cfg, space, src, src_names)
    s = src.state_dict()

    new_names = ["semantickitti", "semanticposs"]
    _, new_space, model = _model_and_setup(new_names, seed=5)
    report = initialise_from(model, new_names, new_space.names, ckpt)
    t = model.state_dict()
    conv = [k for k in t if k.startswith("backbone.") and t[k].dim() >= 3]
    assert conv and all(torch.equal(t[k], s[k]) for k in conv)
    bn = [k for k in t if k.endswith(".running_mean")]
    assert bn
    for k in bn:
        base = k[: -len("running_mean")]
        for tensor in ("weight", "bias", "running_mean", "running_var"):
            assert t[base + tensor].shape[0] == 2
            assert torch.equal(t[base + tensor][0], s[base + tensor][0])  # semantickitti keeps its row
            assert torch.allclose(t[base + tensor][1], s[base + tensor].mean(0))  # the new domain: mean
    weight = [k for k in t if k.startswith("head.") and k.endswith("weight")][0]
    bias = weight[: -len("weight")] + "bias"
    shared = [c for c in new_space.names if c in space.names]
    new = [c for c in new_space.names if c not in space.names]
    assert shared and new and report.classes_new == new
    for j, c in enumerate(new_space.names):
        if c in space.names:
            assert torch.equal(t[weight][j], s[weight][space.names.index(c)])
            assert torch.equal(t[bias][j], s[bias][space.names.index(c)])
        else:  # fresh rows: not any of the checkpoint's
            assert not any(torch.equal(t[weight][j], row) for row in s[weight])
    assert report.bn_domains["semanticposs"].startswith("mean")

    # A named BN source and head_init=fresh.
    _, _, model2 = _model_and_setup(["semanticposs"], seed=6)
    before = model2.state_dict()[weight].clone()
    initialise_from(model2, ["semanticposs"], UnifiedNames(["semanticposs"]), ckpt, bn_init="nuscenes", head_init="fresh")
    t2 = model2.state_dict()
    assert torch.equal(t2[bn[0]][0], s[bn[0]][1]) and torch.equal(t2[weight], before)


def UnifiedNames(datasets):
    from m3net.data.labels import UnifiedLabelSpace

    return UnifiedLabelSpace(datasets).names


def test_init_clear_errors(tmp_path):
    from m3net.engine.checkpoint import CheckpointError
    from m3net.engine.transfer import InitError, initialise_from

    src_names = ["semantickitti", "nuscenes"]
    cfg, space, src = _model_and_setup(src_names)
    ckpt = _save(tmp_path, cfg, space, src, src_names)
    _, new_space, wide = _model_and_setup(["semanticposs"], channels="[16, 8, 8, 8, 8, 8, 8, 8]")
    with pytest.raises(InitError, match=r"has shape .* in the checkpoint .*channels=\[8, 8"):
        initialise_from(wide, ["semanticposs"], new_space.names, ckpt)
    _, new_space, model = _model_and_setup(["semanticposs"])
    from m3net.config import load_config
    from m3net.models import build_model

    mlp_cfg = load_config("m3net-data", ["data.datasets=[semanticposs]", "model.backbone.name=point_mlp",
                                         "model.backbone.channels=[8, 8]"])
    mlp = build_model(mlp_cfg.model, torch.ones(1, len(new_space.names), dtype=torch.bool), cfg=mlp_cfg)
    with pytest.raises(InitError, match=r"lacks \d+ backbone tensor.*name=minkunet"):
        initialise_from(mlp, ["semanticposs"], new_space.names, ckpt)
    with pytest.raises(InitError, match="bn_init='waymo'"):
        initialise_from(model, ["semanticposs"], new_space.names, ckpt, bn_init="waymo")
    with pytest.raises(InitError, match="model.init=.*nope.pt: no checkpoint"):
        initialise_from(model, ["semanticposs"], new_space.names, tmp_path / "nope.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        initialise_from(model, ["semanticposs"], new_space.names, garbage)


# -- a tiny fine-tuning run ---------------------------------------------------------------------

def test_tiny_finetune_from_a_run(tiny_run, tiny_overrides, tmp_path):
    from m3net.config import load_config
    from m3net.engine import Trainer
    from m3net.engine.checkpoint import load_checkpoint

    overrides = [o for o in tiny_overrides if not o.startswith(("data.voxel_size=", "data.point_range."))] + [
        "data.voxel_size.semanticposs=0.5", "data.point_range.semanticposs=[-15, -15, -4, 15, 15, 2]",
        "model.backbone.name=point_mlp", "model.backbone.channels=[16, 16]", f"experiment.output_dir={tmp_path}",
        f"model.init={tiny_run}", "data.label_budget=half"]
    trainer = Trainer(load_config("finetune-semanticposs", overrides))
    source = load_checkpoint(Path(tiny_run) / "checkpoints" / "last.pt")["model"]
    key = next(k for k in source if k.startswith("backbone.") and source[k].dim() == 2 and source[k].shape[0] > 3)
    assert torch.equal(trainer.model.state_dict()[key].cpu(), source[key])  # initialised from the run
    trainer.train()
    run = trainer.run_dir
    log = (run / "train.log").read_text()
    assert "initialised from" in log and "semanticposs <- mean of semantickitti/nuscenes/waymo" in log
    listing = (run / "label_budget" / "semanticposs-train.txt").read_text().splitlines()
    kept = [line for line in listing if not line.startswith("#")]
    assert listing[0].startswith("# label budget half") and len(kept) == 2  # half of 3 train frames, rounded
    assert len(trainer.train_set.domains[0].dataset) == 2
    after = load_checkpoint(run / "checkpoints" / "last.pt")
    assert after["meta"]["names"] == ["semanticposs"] and not torch.equal(after["model"][key], source[key])


@pytest.mark.parametrize("scale", ["tiny", "gpu"])
def test_transfer_tables_driver_configs_resolve(scale, tmp_path, capsys):
    """Every training the benchmark driver would start is a valid config (nothing is trained)."""
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "transfer_tables.py"
    spec = importlib.util.spec_from_file_location("transfer_tables", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--scale", scale, "--dry-run", "--workdir", str(tmp_path), "--json", str(tmp_path / "t.json")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 + 2 * 3 * 2  # 4 source runs; 2 targets x 3 budgets x (m3net-data, scratch)
    assert sum("model.init=" in line for line in lines) == 6 and sum("data.label_budget=1%" in line for line in lines) == 4
