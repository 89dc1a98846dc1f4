"""Label-space alignment wired into the system: CLASSIFIERS['text'] over the run's label space, the
p2t / v2t / i2p loss terms (LOSS_TERMS) on model outputs, checkpoints, the Predictor, and
open-vocabulary prediction (engine.open_vocab, m3net-predict --classes).

Text embeddings come from a small deterministic bag-of-words stand-in patched over
``class_text_embeddings`` (the real MiniLM path is tested in test_encoders.py), so these tests need
no text encoder and can check every embedding by hand.
"""
from __future__ import annotations

import dataclasses
import json
import zlib
from collections import Counter

import numpy as np
import pytest
import torch
from conftest import hand_infonce, realdata_path

from m3net.config import load_config
from m3net.data.collate import PointBatch
from m3net.data.label_spaces import build_label_space
from m3net.engine.criterion import build_criterion
from m3net.engine.data_setup import build_data_setup
from m3net.models import build_model, heads
from m3net.models.encoders import ClassEmbeddings
from m3net.models.text_head import TextClassifierHead

DIM = 12
DATASETS = ["semantickitti", "nuscenes", "waymo"]


def word_vector(word: str) -> torch.Tensor:
    g = torch.Generator().manual_seed(zlib.crc32(word.lower().encode()))
    return torch.randn(DIM, generator=g)


def bag_embedding(prompts) -> torch.Tensor:
    """Stand-in text encoder: unit mean of the word vectors of all prompts (same words -> same vector)."""
    v = sum(word_vector(w) for p in prompts for w in p.replace("-", " ").split())
    return torch.nn.functional.normalize(v, dim=0)


class FakeText:
    calls = 0

    def __call__(self, text_cfg, classes, **kwargs):
        FakeText.calls += 1
        emb = torch.stack([bag_embedding(p) for _, p in classes])
        return ClassEmbeddings(names=[n for n, _ in classes], prompts=[list(p) for _, p in classes], templates=["{}"],
                               embeddings=emb, encoder="bag-of-words-test", key="test")


@pytest.fixture
def fake_text(monkeypatch):
    import m3net.models.encoders as encoders
    import m3net.models.encoders.text_embeddings as text_embeddings

    fake = FakeText()
    monkeypatch.setattr(encoders, "class_text_embeddings", fake)
    monkeypatch.setattr(text_embeddings, "class_text_embeddings", fake)
    return fake


def dl_cfg(*extra):
    return load_config("quickstart-dl", ["model.backbone.name=point_mlp", "model.backbone.channels=[8, 8]",
                                         "experiment.progress_bar=false", *extra])


def setup_and_model(cfg):
    setup = build_data_setup(cfg, need_data=False)
    model = build_model(cfg.model, torch.from_numpy(setup.class_masks), cfg=cfg, dataset_names=setup.names,
                        unified_names=setup.unified_names)
    return setup, model


def mixed_batch(domains=(0, 1, 2), n=60, seed=0, num_classes=None, setup=None):
    """Points of len(domains) samples; labels drawn from each sample's own classes."""
    g = torch.Generator().manual_seed(seed)
    per = n // len(domains)
    coord = torch.rand(per * len(domains), 3, generator=g) * 3
    batch_index = torch.arange(len(domains)).repeat_interleave(per)
    labels = []
    for d in domains:
        allowed = torch.from_numpy(setup.class_masks[d]).nonzero().flatten()
        pick = allowed[torch.randint(0, 3, (per,), generator=g)]  # three classes per sample: others absent
        labels.append(pick)
    return PointBatch(coord=coord, feat=torch.cat([coord, torch.rand(coord.shape[0], 1, generator=g)], 1),
                      batch=batch_index, offsets=torch.arange(len(domains) + 1) * per, domain=torch.tensor(domains),
                      voxel_size=torch.full((len(domains), 3), 0.5, dtype=torch.float64), segment=torch.cat(labels))


def test_text_classifier_is_registered_over_the_per_dataset_label_space(fake_text):
    cfg = dl_cfg()
    setup, model = setup_and_model(cfg)
    space = build_label_space(DATASETS, "per_dataset")
    assert setup.label_space_mode == "per_dataset" and setup.unified_names == space.names and setup.class_masks.shape == (3, 57)
    assert setup.to_meta()["label_space"] == "per_dataset"
    head = model.head
    assert isinstance(head, TextClassifierHead) and head.num_classes == 57
    # Every slot is embedded from its own dataset's prompts: SemanticKITTI vegetation (trees) != Waymo's (with grass).
    kitti, waymo = space.names.index("semantickitti:vegetation"), space.names.index("waymo:Vegetation")
    assert torch.allclose(head.class_embeddings[kitti], bag_embedding(["tree"]), atol=1e-6)
    assert torch.allclose(head.class_embeddings[waymo], bag_embedding(space.prompts[waymo]), atol=1e-6)
    assert not torch.allclose(head.class_embeddings[kitti], head.class_embeddings[waymo])
    assert "head.class_embeddings" in model.state_dict() and "head.class_embeddings" not in dict(model.named_parameters())

    batch = mixed_batch(setup=setup)
    model.eval()
    out = model(batch)
    masks = torch.from_numpy(setup.class_masks)[out.voxel_domain]
    assert torch.isinf(out.voxel_logits[~masks]).all() and torch.isfinite(out.voxel_logits[masks]).all()
    # logits = cos(projected feature, text embedding) / tau, by hand:
    f = torch.nn.functional.normalize(head.projection(out.features.feats), dim=1)
    expected = f @ torch.nn.functional.normalize(head.class_embeddings, dim=1).t() / head.temperature
    assert torch.allclose(out.voxel_logits[masks], expected[masks], atol=1e-4)

    unified = dl_cfg("model.head.label_space=unified")
    setup_u, model_u = setup_and_model(unified)
    assert setup_u.class_masks.shape == (3, 30) and model_u.head.num_classes == 30




def voxel_labels_by_hand(point_labels, point2voxel, num_voxels):
    votes = [Counter() for _ in range(num_voxels)]
    for label, voxel in zip(point_labels, point2voxel):
        if label >= 0:
            votes[voxel][label] += 1
    # ties: the smallest class id (argmax of the vote table)
    return [min(v, key=lambda c: (-v[c], c)) if v else -1 for v in votes]


def test_p2t_term_is_the_hand_computed_loss_on_the_model_output(fake_text):
    cfg = dl_cfg("alignment.p2t=0.5")
    setup, model = setup_and_model(cfg)
    criterion = build_criterion(cfg, model)
    assert set(criterion.terms) == {"segmentation", "p2t"}
    batch = mixed_batch(setup=setup)
    out = model(batch)
    total, parts = criterion(batch, out)
    logits = out.voxel_logits.detach().double().tolist()
    labels = voxel_labels_by_hand(batch.segment.tolist(), out.point2voxel.tolist(), out.voxel_logits.shape[0])
    expected = hand_infonce(logits, labels, out.voxel_domain.tolist(), setup.class_masks)
    assert float(parts["p2t"]) == pytest.approx(expected, rel=1e-5)
    assert float(total.detach()) == pytest.approx(float(parts["cross_entropy"] + parts["lovasz"]) + 0.5 * expected, rel=1e-5)


def test_p2t_negatives_stay_in_the_batch_datasets_and_absent_classes_add_nothing(fake_text):
    cfg = dl_cfg("alignment.p2t=1.0")
    setup, model = setup_and_model(cfg)
    model.eval()
    term = build_criterion(cfg, model).terms["p2t"]
    batch = mixed_batch(domains=(0, 0), setup=setup)  # SemanticKITTI only, three of its classes present
    out = model(batch)
    base = float(term(batch, out)[0].detach())
    emb = model.head.class_embeddings
    kitti = set(np.flatnonzero(setup.class_masks[0]).tolist())
    present = set(batch.segment.tolist())
    # A text every voxel is close to (cos ~ 1, logit ~ 1 / tau): a strong negative wherever it counts.
    strong = torch.nn.functional.normalize(model.head.embed(out.features.feats).mean(0), dim=0).detach()
    # Another dataset's class: not a negative of SemanticKITTI voxels, moving its text changes nothing.
    other = np.flatnonzero(setup.class_masks[2])[0]
    emb[other] = strong
    assert float(term(batch, model(batch))[0].detach()) == pytest.approx(base, rel=1e-6)
    # A SemanticKITTI class absent from the batch is still a negative: moving it changes the loss ...
    absent = sorted(kitti - present)[0]
    emb[absent] = strong
    moved = float(term(batch, model(batch))[0].detach())
    assert moved > base + 0.5
    # ... but it adds no term of its own: the number of terms is the present classes (hand formula).
    out = model(batch)
    labels = voxel_labels_by_hand(batch.segment.tolist(), out.point2voxel.tolist(), out.voxel_logits.shape[0])
    assert moved == pytest.approx(hand_infonce(out.voxel_logits.double().tolist(), labels, out.voxel_domain.tolist(),
                                           setup.class_masks), rel=1e-5)


def test_p2t_gradients_reach_the_point_branch_only(fake_text):
    cfg = dl_cfg("alignment.p2t=1.0")
    setup, model = setup_and_model(cfg)
    batch = mixed_batch(setup=setup)
    loss, _ = build_criterion(cfg, model).terms["p2t"](batch, model(batch))
    loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert grads["head.logit_scale"] is not None and grads["head.projection.weight"].abs().sum() > 0
    assert any(n.startswith("backbone.") and g is not None and g.abs().sum() > 0 for n, g in grads.items())
    assert not model.head.class_embeddings.requires_grad  # frozen text side (a buffer; the encoder is not in the model)
    assert not any("text_encoder" in n or "image_encoder" in n for n, _ in model.named_parameters())


def test_label_terms_refuse_configs_that_cannot_work(fake_text):
    cfg = load_config("quickstart", ["model.backbone.name=point_mlp", "model.backbone.channels=[8, 8]", "alignment.p2t=1.0"])
    setup, model = setup_and_model(cfg)
    with pytest.raises(ValueError, match="needs the text classifier \\(model.head.type: text"):
        build_criterion(cfg, model)
    cfg = dl_cfg("alignment.v2t=1.0")
    setup, model = setup_and_model(cfg)
    with pytest.raises(ValueError, match="set cameras.enabled: true"):
        build_criterion(cfg, model)
    cfg = dl_cfg("alignment.v2t=1.0", "alignment.label.pixel_projection=identity")
    with pytest.raises(ValueError, match="would train nothing"):
        build_criterion(cfg, setup_and_model(cfg)[1])
    cfg = dl_cfg("cameras.enabled=true", "alignment.i2p=1.0")  # the teacher's projection would stay random
    with pytest.raises(ValueError, match="projection nothing trains"):
        build_criterion(cfg, setup_and_model(cfg)[1])
    with pytest.raises(Exception, match="model.head.label_space"):
        dl_cfg("model.head.label_space=merged")


class FakePixels(torch.nn.Module):
    """Stands for the `pixels` head: every third point paired with a fixed random 5-d image feature."""

    def forward(self, features, batch, out):
        from m3net.data.cameras import PixelPairs

        index = torch.arange(0, batch.coord.shape[0], 3)
        g = torch.Generator().manual_seed(1)
        feats = torch.randn(index.numel(), 5, generator=g)
        return {"pixel_pairs": PixelPairs(index, torch.zeros_like(index), torch.zeros(index.numel(), 2)),
                "pair_image_features": feats}


@pytest.fixture
def fake_pixels(monkeypatch):
    import m3net.models.pixel_text_head as pixel_text_head

    monkeypatch.setitem(heads.AUX_HEADS, "pixels", lambda ctx: FakePixels())
    monkeypatch.setattr(pixel_text_head, "_image_channels", lambda ctx: 5)


def test_v2t_and_i2p_terms_on_pairs_and_where_their_gradients_go(fake_text, fake_pixels):
    from m3net.losses.label_alignment import image_to_point_loss

    cfg = dl_cfg("cameras.enabled=true", "alignment.p2t=0", "alignment.v2t=1.0", "alignment.i2p=1.0")
    setup, model = setup_and_model(cfg)
    assert list(model.aux_heads) == ["pixels", "pixel_text"]
    criterion = build_criterion(cfg, model)
    assert set(criterion.terms) == {"segmentation", "v2t", "i2p"}
    batch = mixed_batch(setup=setup)
    out = model(batch)
    pixel_logits = out.extras["pixel_text_logits"]
    index = out.extras["pixel_pairs"].point_index
    pair_domain = batch.domain[batch.batch[index]]
    masks = torch.from_numpy(setup.class_masks)
    assert torch.isinf(pixel_logits[~masks[pair_domain]]).all()
    _, parts = criterion(batch, out)
    # v2t by hand: pixels take their point's label and dataset.
    expected_v2t = hand_infonce(pixel_logits.detach().double().tolist(), batch.segment[index].tolist(), pair_domain.tolist(),
                            setup.class_masks)
    assert float(parts["v2t"]) == pytest.approx(expected_v2t, rel=1e-5)
    # i2p by hand: 1 - cos over the pair's dataset classes, against the pair's voxel logits.
    point = out.voxel_logits[out.point2voxel[index]].detach()
    cos = []
    for k in range(index.numel()):
        allowed = masks[pair_domain[k]]
        a, b = pixel_logits[k, allowed].detach().double(), point[k, allowed].double()
        cos.append(1 - float(a @ b / (a.norm() * b.norm())))
    assert float(parts["i2p"]) == pytest.approx(sum(cos) / len(cos), rel=1e-5)

    def grads_of(name):
        model.zero_grad(set_to_none=True)
        loss, _ = criterion.terms[name](batch, model(batch))
        loss.backward()
        return {n: p.grad for n, p in model.named_parameters()}

    g = grads_of("v2t")   # L_v2t: the pixel projection (and its tau) only
    assert g["aux_heads.pixel_text.text.projection.weight"].abs().sum() > 0
    assert all(v is None for n, v in g.items() if not n.startswith("aux_heads.pixel_text"))
    g = grads_of("i2p")   # L_i2p: the point branch only (image side detached)
    assert all(v is None for n, v in g.items() if n.startswith("aux_heads.pixel_text"))
    assert g["head.projection.weight"].abs().sum() > 0
    assert any(n.startswith("backbone.") and v is not None and v.abs().sum() > 0 for n, v in g.items())
    assert image_to_point_loss(pixel_logits, point).requires_grad is False  # detached inputs stay detached
    model.eval()
    assert "pixel_text_logits" not in model(batch).extras  # prediction needs the point logits only


def test_pair_losses_are_a_finite_zero_without_pairs(fake_text, fake_pixels, monkeypatch):
    class NoPairs(FakePixels):
        def forward(self, features, batch, out):
            from m3net.data.cameras import PixelPairs

            empty = torch.zeros(0, dtype=torch.long)
            return {"pixel_pairs": PixelPairs(empty, empty, torch.zeros(0, 2)), "pair_image_features": torch.zeros(0, 5)}

    monkeypatch.setitem(heads.AUX_HEADS, "pixels", lambda ctx: NoPairs())
    cfg = dl_cfg("cameras.enabled=true", "alignment.v2t=1.0", "alignment.i2p=1.0")
    setup, model = setup_and_model(cfg)
    batch = mixed_batch(setup=setup)
    total, parts = build_criterion(cfg, model)(batch, model(batch))
    assert float(parts["v2t"]) == 0.0 and float(parts["i2p"]) == 0.0 and torch.isfinite(total)
    total.backward()


@pytest.fixture(scope="module")
def trained_dl_run(tiny_overrides, tmp_path_factory):
    """A 2-iteration quickstart-dl run (decoupled BN, mixed-dataset batches, text head, L_p2t) with the stand-in text."""
    import m3net.models.encoders as encoders
    import m3net.models.encoders.text_embeddings as text_embeddings
    from m3net.engine import Trainer

    mp = pytest.MonkeyPatch()
    mp.setattr(encoders, "class_text_embeddings", FakeText())
    mp.setattr(text_embeddings, "class_text_embeddings", FakeText())
    try:
        overrides = ["model.backbone.name=point_mlp", "model.backbone.channels=[16, 16]",
                     f"experiment.output_dir={tmp_path_factory.mktemp('runs_dl')}", "data.mix_batches=true"]
        trainer = Trainer(load_config("quickstart-dl", tiny_overrides + overrides))
        assert trainer.cfg.model.norm.type == "decoupled"
        trainer.train()
        records = [line for line in (trainer.run_dir / "train.log").read_text().splitlines() if "p2t" in line]
        yield trainer, records
    finally:
        mp.undo()


def test_training_checkpoint_and_prediction_without_the_text_encoder(trained_dl_run, monkeypatch):
    from m3net.engine import Trainer
    from m3net.engine.loaded_run import load_run
    import m3net.models.encoders as encoders

    trainer, records = trained_dl_run
    assert records, "loss_p2t is logged"

    def no_encoder(*args, **kwargs):
        raise AssertionError("a restored model must take its class embeddings from the checkpoint")

    monkeypatch.setattr(encoders, "class_text_embeddings", no_encoder)
    run = load_run(trainer.run_dir, need_data=False)
    assert run.setup.label_space_mode == "per_dataset"
    assert torch.equal(run.model.head.class_embeddings.cpu(), trainer.model.head.class_embeddings.cpu())
    scan = trainer.setup.reader("waymo", "val")[0]
    labels = run.predictor.predict_scan(scan)
    assert labels.shape == (scan.num_points,) and labels.min() >= 0 and labels.max() < 22  # Waymo's own train ids
    assert np.array_equal(labels, trainer.predictor.predict_scan(scan))
    # m3net-eval scores the restored text-head model on every dataset's own classes.
    from m3net.cli import evaluate

    assert evaluate.main([str(trainer.run_dir), "--json", str(trainer.run_dir / "eval.json"), "--no-per-class"]) == 0
    scores = json.loads((trainer.run_dir / "eval.json").read_text())["datasets"]
    assert sorted(scores) == sorted(DATASETS)
    assert [len(scores[d]["per_class"]) for d in DATASETS] == [19, 16, 22]  # each dataset's own classes
    # Resume continues from the checkpoint (text embeddings again from it).
    resumed = Trainer(run.cfg, resume=trainer.run_dir / "checkpoints" / "last.pt")
    assert resumed.global_step == trainer.global_step
    assert torch.equal(resumed.model.head.class_embeddings.cpu(), trainer.model.head.class_embeddings.cpu())
    resumed.close()


def test_open_vocabulary_with_the_training_classes_reproduces_the_supervised_prediction(trained_dl_run, fake_text):
    from m3net.engine.loaded_run import load_run
    from m3net.engine.open_vocab import OpenVocabularyPredictor

    trainer, _ = trained_dl_run
    run = load_run(trainer.run_dir, need_data=False)
    scan = trainer.setup.reader("nuscenes", "val")[0]
    supervised = run.predictor.predict_scan(scan)
    space = run.setup.label_space
    own = {name.split(":", 1)[1]: space.prompts[slot] for slot, name in enumerate(space.names) if name.startswith("nuscenes:")}
    ov = OpenVocabularyPredictor.from_run(run, own)  # the class -> prompts mapping a YAML file would give
    assert ov.class_names == list(run.setup.class_names["nuscenes"])
    assert np.array_equal(ov.predict_scan(scan), supervised)
    assert run.model.head.num_classes == 57 and run.model.class_masks.shape == (3, 57)  # the run's model is untouched
    free = OpenVocabularyPredictor.from_run(run, "road, car, person, tree")
    ids = free.predict_scan(scan)
    assert ids.shape == (scan.num_points,) and set(np.unique(ids).tolist()) <= {0, 1, 2, 3}
    # A sensor the model never saw: its own geometry, a trained dataset's BatchNorm statistics.
    from m3net.data.datasets import dataset_info
    from m3net.engine.data_setup import resolve_voxel_size

    held_out = dataclasses.replace(scan, dataset="semanticposs")
    sample = free.sample_from_scan(held_out, as_dataset="waymo")
    assert sample["domain"] == run.setup.names.index("waymo")
    assert tuple(sample["voxel_size"]) == resolve_voxel_size(run.cfg.data, "semanticposs")
    assert run.cfg.data.ground_alignment.mode == "sensor_height"
    np.testing.assert_allclose(sample["coord"][:, 2], scan.points[:, 2] + dataset_info("semanticposs").origin_height, atol=1e-5)
    run.model.train()  # a caller's training mode survives a prediction through the head-swapped copy
    assert free.predict_scan(held_out, as_dataset="waymo").shape == ids.shape
    assert all(module.training for module in run.model.modules())
    run.model.eval()
    with pytest.raises(ValueError, match="not 'semanticposs'.*as-dataset"):
        free.predict_scan(held_out)
    with pytest.raises(ValueError, match="as_dataset must be one of"):
        free.predict_scan(held_out, as_dataset="rellis3d")


def test_predict_cli_classes(trained_dl_run, fake_text, tmp_path, tiny_run, capsys):
    from m3net.cli import predict

    trainer, _ = trained_dl_run
    scan_file = trainer.setup.reader("semantickitti", "val")[0].source
    assert predict.main([str(trainer.run_dir), scan_file, "--dataset", "semantickitti", "--classes", "road, car, tree",
                         "--out", str(tmp_path), "--no-png"]) == 0
    stem = __import__("pathlib").Path(scan_file).name.split(".")[0]  # 000123.bin -> 000123
    ids = np.load(tmp_path / f"{stem}_open_vocab.npy")
    assert (tmp_path / f"{stem}_open_vocab_classes.txt").read_text().split("\n")[:3] == ["road", "car", "tree"]
    assert ids.dtype == np.int32 and ids.max() < 3
    yaml_file = tmp_path / "classes.yaml"
    yaml_file.write_text("ground: [road, sidewalk]\nthing: car\n")
    assert predict.main([str(trainer.run_dir), scan_file, "--dataset", "semantickitti", "--classes", str(yaml_file),
                         "--out", str(tmp_path / "y"), "--no-png"]) == 0
    # A linear-head model cannot: a clear error in the user's words, before any text encoder is loaded.
    calls = FakeText.calls
    assert predict.main([str(tiny_run), scan_file, "--dataset", "semantickitti", "--classes", "road, car",
                         "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "needs a model trained with the text classifier" in err and "Sequential" not in err and "Linear" not in err
    assert FakeText.calls == calls
    # the picture has a legend and a title (wider than the 80 x 80 raster), the notes of the closed-set mode
    real_scan = str(realdata_path("spvnas/assets/000000.bin"))
    assert predict.main([str(trainer.run_dir), real_scan, "--dataset", "semantickitti", "--classes", "road, car, tree",
                         "--out", str(tmp_path / "real"), "--bev-extent", "20", "--bev-resolution", "0.5"]) == 0
    captured = capsys.readouterr()
    assert "trained on the SYNTHETIC benchmark" in captured.err
    assert "lie outside the training clip box" in captured.out
    from PIL import Image

    with Image.open(tmp_path / "real" / "000000_open_vocab_bev.png") as image:
        assert image.width > 80 and image.height >= 80
    assert predict.main([str(trainer.run_dir), scan_file, "--dataset", "semantickitti", "--classes", "road, , car",
                         "--out", str(tmp_path)]) == 2
    assert "empty class name" in capsys.readouterr().err


@pytest.mark.parametrize("preset, classes, terms", [
    ("m3net-dl", 57, {"segmentation", "p2t", "v2t", "i2p"}),
    ("m3net-full-panoptic", 57, {"segmentation", "p2t", "v2t", "i2p", "cma", "v2p", "instance_offset"}),
    ("quickstart-dl", 57, {"segmentation", "p2t"}),
    ("zeroshot-dl", 35, {"segmentation", "p2t"}),
    ("m3net", 57, {"segmentation", "p2t", "v2t", "i2p", "cma", "v2p"}),
    ("quickstart-m3net", 57, {"segmentation", "p2t", "v2t", "i2p", "cma", "v2p"}),
])
def test_label_presets_build_the_text_head_and_their_terms(fake_text, preset, classes, terms):
    cfg = load_config(preset, ["model.backbone.name=point_mlp", "model.backbone.channels=[8, 8]"])
    setup, model = setup_and_model(cfg)
    assert isinstance(model.head, TextClassifierHead) and model.head.num_classes == classes
    assert set(build_criterion(cfg, model).terms) == terms
    if "v2t" in terms:
        order = list(model.aux_heads)  # the image features are sampled before the heads that read them
        assert "pixel_text" in order and order.index("pixels") < order.index("pixel_text")


def test_full_method_trains_with_real_pixel_pairs(fake_text, tiny_overrides, tmp_path):
    """quickstart-m3net for 2 iterations: the pixels head's real pairs feed L_v2t / L_i2p."""
    from m3net.engine import Trainer

    trainer = Trainer(load_config("quickstart-m3net", tiny_overrides + [
        "model.backbone.name=point_mlp", "model.backbone.channels=[16, 16]", f"experiment.output_dir={tmp_path}",
        "train.log_interval=1"]))
    seen = []
    original = trainer.criterion.forward

    def spy(batch, out):
        seen.append(int(out.extras["pixel_pairs"].point_index.numel()))
        return original(batch, out)

    trainer.criterion.forward = spy
    trainer.train()
    assert seen and min(seen) > 0  # the synthetic scans have cameras: real pairs every step
    lines = [line for line in (trainer.run_dir / "train.log").read_text().splitlines() if "loss_v2t=" in line]
    assert lines and all("loss_i2p=" in line and "nan" not in line for line in lines)


def test_a_checkpoint_older_than_new_config_keys_still_loads(trained_dl_run, tmp_path):
    """Keys added to base.yaml after a checkpoint was written are filled with their defaults (warned)."""
    from m3net.engine.checkpoint import load_checkpoint, save_checkpoint
    from m3net.engine.loaded_run import load_run

    trainer, _ = trained_dl_run
    state = load_checkpoint(trainer.run_dir / "checkpoints" / "last.pt", map_location="cpu")
    del state["config"]["feature_alignment"]["enabled"]
    del state["config"]["alignment"]["v2t"]
    old = save_checkpoint(state, tmp_path / "old.pt")
    with pytest.warns(UserWarning, match="predates 2 key.*alignment.v2t, feature_alignment.enabled"):
        run = load_run(old, need_data=False)
    assert run.cfg.feature_alignment.enabled is False and run.cfg.alignment.v2t == 0.0
    scan = trainer.setup.reader("semantickitti", "val")[0]
    assert np.array_equal(run.predictor.predict_scan(scan), trainer.predictor.predict_scan(scan))
