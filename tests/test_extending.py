"""The README's "Extending m3net" section, run as written: its code blocks register a backbone, a loss
term, an auxiliary head, a file format and a dataset, and its YAML block is the preset that uses them."""
from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import two_sample_batch
from m3net.config import load_config
from m3net.data import DataFormatError
from m3net.data.datasets import DATASETS, FILE_FORMATS, DatasetInfo, dataset_info
from m3net.engine.criterion import LOSS_TERMS, build_criterion
from m3net.engine.data_setup import resolve_voxel_size
from m3net.models import AUX_HEADS, BACKBONES, CLASSIFIERS, build_model

README = Path(__file__).resolve().parents[1] / "README.md"
REGISTRIES = (BACKBONES, CLASSIFIERS, AUX_HEADS, LOSS_TERMS, DATASETS, FILE_FORMATS)


def _section_blocks() -> dict[str, list[str]]:
    text = README.read_text()
    match = re.search(r"^## Extending m3net\n(.*?)(?=^## )", text, flags=re.S | re.M)
    assert match, "README has no '## Extending m3net' section"
    blocks: dict[str, list[str]] = {}
    for lang, body in re.findall(r"^```(\w+)\n(.*?)^```", match.group(1), flags=re.S | re.M):
        blocks.setdefault(lang, []).append(body)
    return blocks


@pytest.fixture
def readme_extensions(tmp_path, monkeypatch):
    """The section's Python blocks saved as the module ``my_extensions`` (on sys.path) and its preset
    file, which imports it through ``plugins``; the registries are put back after."""
    before = [set(r) for r in REGISTRIES]
    blocks = _section_blocks()
    assert len(blocks.get("python", [])) == 5 and len(blocks.get("yaml", [])) == 1
    (tmp_path / "my_extensions.py").write_text("\n\n".join(blocks["python"]))
    preset = tmp_path / "my_preset.yaml"
    preset.write_text(blocks["yaml"][0])
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        yield preset
    finally:
        sys.modules.pop("my_extensions", None)
        for registry, names in zip(REGISTRIES, before):
            for name in set(registry) - names:
                del registry[name]


def test_the_readme_extensions_build_train_and_read(readme_extensions, tmp_path):
    assert "tiny_mlp" not in BACKBONES
    cfg = load_config(readme_extensions)  # imports my_extensions through plugins
    ns = vars(sys.modules["my_extensions"])

    masks = torch.tensor([[True, True, False], [False, True, True]])
    model = build_model(cfg.model, masks, cfg=cfg, dataset_names=("semantickitti", "nuscenes"))
    assert type(model.backbone) is ns["TinyMLP"] and model.backbone.out_channels == 24  # width from the config
    assert list(model.aux_heads) == ["voxel_norm"]
    batch = two_sample_batch()
    out = model(batch)
    assert torch.allclose(out.extras["voxel_feature_norm"], out.features.feats.norm(dim=1))

    total, parts = build_criterion(cfg, model)(batch, out)
    assert set(parts) == {"cross_entropy", "lovasz", "feature_norm"}
    assert torch.allclose(parts["feature_norm"], out.features.feats.pow(2).mean())
    assert torch.allclose(total, parts["cross_entropy"] + parts["lovasz"] + 0.1 * parts["feature_norm"])

    assert DATASETS["mylidar"] is ns["MyLidarDataset"]
    assert dataset_info("mylidar").origin_height == pytest.approx(1.6)
    assert resolve_voxel_size(cfg.data, "mylidar") == (0.1, 0.1, 0.1)

    rows = np.array([[1.0, 2.0, 3.0, 0.5], [4.0, 5.0, 6.0, 2.0]], np.float32)
    scan_file = tmp_path / "scan.txt"
    np.savetxt(scan_file, rows)
    points, features = FILE_FORMATS["xyzi_text"]().read_points(scan_file, "mylidar")
    assert np.array_equal(points, rows[:, :3]) and np.array_equal(features[:, 0], [0.5, 1.0])
    assert DatasetInfo("textlidar", 0.1, (0, 0, 0, 1, 1, 1), 1.0, "xyzi_text", "*.txt").file_format == "xyzi_text"
    np.savetxt(scan_file, rows[:, :3])
    with pytest.raises(DataFormatError, match=r"scan\.txt.*expected 4 columns"):
        FILE_FORMATS["xyzi_text"]().read_points(scan_file, "mylidar")


def test_without_its_config_keys_an_extension_stays_out(readme_extensions):
    load_config(readme_extensions)
    cfg = load_config("quickstart", ["model.backbone.name=point_mlp", "model.backbone.channels=[8, 8]"])
    model = build_model(cfg.model, torch.tensor([[True, True, False], [False, True, True]]), cfg=cfg)
    assert "voxel_norm" not in model.aux_heads
    assert "feature_norm" not in build_criterion(cfg, model).terms


def test_a_name_registered_twice_or_unknown_is_refused(readme_extensions):
    load_config(readme_extensions)
    ns = vars(sys.modules["my_extensions"])
    with pytest.raises(ValueError, match="backbone 'tiny_mlp' is already registered"):
        BACKBONES.register("tiny_mlp")(ns["VoxelNormHead"])
    with pytest.raises(ValueError, match=r"model.backbone.name must be one of \[.*'tiny_mlp'.*\], got 'tiny'"):
        BACKBONES.lookup("tiny")
    cfg = load_config("quickstart", ["model.backbone.name=tiny_mlp", "+model.backbone.tiny_mlp={widht: 8}"])
    with pytest.raises(ValueError, match=r"tiny_mlp: TinyMLP takes no \['widht'\]"):
        build_model(cfg.model, torch.ones(1, 3, dtype=torch.bool), cfg=cfg)


def test_registry_order_is_after_then_name_and_loops_are_refused():
    from m3net.registry import Registry

    reg = Registry("thing")
    for name, after in (("zeta", ()), ("reader", ("writer",)), ("alpha", ()), ("writer", ("zeta",))):
        reg.register(name, after=after)(lambda: None)
    assert list(reg) == ["alpha", "zeta", "writer", "reader"]  # not the registration order
    reg.register("loop", after=("loop2",))(lambda: None)
    reg.register("loop2", after=("loop",))(lambda: None)
    with pytest.raises(ValueError, match=r"thing entries \['loop', 'loop2'\] wait on each other"):
        list(reg)


def test_a_stored_config_imports_its_plugins_and_a_missing_one_is_named(readme_extensions):
    from m3net.config import ConfigError, config_from_dict

    stored = load_config(readme_extensions).to_dict()  # what a checkpoint keeps
    sys.modules.pop("my_extensions")
    del BACKBONES["tiny_mlp"]
    config_from_dict(stored)  # m3net-eval / m3net-predict rebuild the run's config this way
    assert BACKBONES["tiny_mlp"] is sys.modules["my_extensions"].TinyMLP
    with pytest.raises(ConfigError, match=r"plugins: cannot import 'no_such_extensions'"):
        load_config("quickstart", ["plugins=[no_such_extensions]"])


def test_a_registered_file_format_decides_where_batch_predictions_go(tmp_path):
    """Batch prediction asks the dataset's FileFormat for the scans of a folder, their names and
    their files: a new format (SemanticKITTI's files, every prediction flat in one folder named
    <sequence>-<stem>) changes the layout with no change to m3net.engine.batch_predict."""
    from m3net.data.datasets import PredictionPaths, SemanticKITTIDataset
    from m3net.data.datasets.formats import KittiFormat
    from m3net.data.labels import load_labelmaps
    from m3net.engine.batch_predict import plan_inputs

    @FILE_FORMATS.register("flat_kitti_test")
    class FlatKittiFormat(KittiFormat):
        group_name = "drive"

        def prediction_paths(self, out, key, split):
            return PredictionPaths(out / "flat" / f"{key.group}-{key.stem}.label")

    try:
        @DATASETS.register()
        class FlatKittiDataset(SemanticKITTIDataset):
            name = "flatkitti_test"
            info = DatasetInfo("flatkitti_test", 0.05, (-50.0, -50.0, -4.0, 50.0, 50.0, 2.0), 1.73, "flat_kitti_test",
                               "sequences/<XX>/velodyne/*.bin")

        velodyne = tmp_path / "sequences" / "08" / "velodyne"
        velodyne.mkdir(parents=True)
        scan = np.zeros((5, 4), np.float32)
        scan[:, 0] = np.arange(5)
        for stem in ("000000", "000001"):
            scan.tofile(velodyne / f"{stem}.bin")
        plan = plan_inputs("flatkitti_test", velodyne.parent, tmp_path / "out")
        assert plan.description.startswith("drive 08 folder")
        assert [job.semantic for job in plan.jobs] == [tmp_path / "out" / "flat" / f"08-{s}.label" for s in ("000000", "000001")]
        assert plan.source[0].num_points == 5 and plan.source[0].semantic is None  # no label file beside it
        plan.layout.label_map = load_labelmaps(["semantickitti"])["semantickitti"]
        written = plan.layout.write(plan.jobs[1], np.arange(5) % 3, None)
        assert written == [plan.jobs[1].semantic] and np.fromfile(written[0], np.uint32).shape == (5,)
        assert not (tmp_path / "out" / "sequences").exists()
    finally:
        DATASETS.pop("flatkitti_test", None)
        del FILE_FORMATS["flat_kitti_test"]


def test_a_reader_names_its_frames_for_batch_prediction(tmp_path):
    """ScanDataset.frame_key: a reader whose frames are files gets them named by file stem, in no
    group (KITTI object keeps the default); SemanticKITTI names them <sequence>/<file> in the
    sequence's group."""
    from m3net.data.datasets import FrameKey, KittiObjectDataset, SemanticKITTIDataset

    velodyne = tmp_path / "training" / "velodyne"
    velodyne.mkdir(parents=True)
    np.zeros((3, 4), np.float32).tofile(velodyne / "000007.bin")
    assert KittiObjectDataset(tmp_path, "training").frame_key(0) == FrameKey("000007.bin", "000007", None)
    sequence = tmp_path / "kitti" / "sequences" / "08" / "velodyne"
    sequence.mkdir(parents=True)
    np.zeros((3, 4), np.float32).tofile(sequence / "000003.bin")
    assert SemanticKITTIDataset(tmp_path / "kitti", "val").frame_key(0) == FrameKey("08/000003.bin", "000003", "08")
