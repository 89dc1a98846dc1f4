"""Config system: presets, inheritance, overrides and the errors users see."""
from __future__ import annotations

import pytest
import yaml

from m3net.config import (
    ConfigError,
    ConfigKeyError,
    apply_overrides,
    list_presets,
    load_config,
    save_config,
)
from m3net.engine.data_setup import resolve_point_range, resolve_voxel_size

PAPER_PRESETS = ["single-semantickitti", "single-nuscenes", "single-waymo", "naive-joint", "m3net-data"]


@pytest.mark.parametrize("name", PAPER_PRESETS + ["quickstart"])
def test_presets_resolve(name):
    assert name in list_presets()
    cfg = load_config(name)
    assert cfg.experiment.preset == name
    assert cfg.optimizer.lr == pytest.approx(0.002) and cfg.optimizer.weight_decay == pytest.approx(0.005)
    assert set(cfg) >= {"data", "model", "train", "loss", "augment", "eval"}


def test_presets_encode_the_paper_settings():
    m3 = load_config("m3net-data")
    assert m3.model.norm.type == "decoupled" and m3.data.ground_alignment.mode == "sensor_height"
    # null = the dataset's default (DatasetInfo): the paper's 0.05 / 0.1 / 0.05 m voxels
    assert [resolve_voxel_size(m3.data, n) for n in ("semantickitti", "nuscenes", "waymo")] == [
        (0.05,) * 3, (0.1,) * 3, (0.05,) * 3]
    assert resolve_voxel_size(load_config("m3net-data", ["data.voxel_size.nuscenes=0.2"]).data, "nuscenes") == (0.2,) * 3
    assert resolve_point_range(m3.data, "nuscenes") == [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]
    naive = load_config("naive-joint")
    assert naive.model.norm.type == "batchnorm" and naive.data.shared_voxel_size == 0.05
    assert naive.data.ground_alignment.mode == "none"
    assert load_config("single-nuscenes").data.datasets == ["nuscenes"]
    assert m3.model.backbone.channels == [32, 64, 128, 256, 256, 128, 96, 96]


def test_dotted_overrides_and_types():
    cfg = load_config("m3net-data", ["data.voxel_size.nuscenes=0.2", "train.epochs=3", "optimizer.lr=1",
                                     "data.datasets=[nuscenes]", "model.norm.sync=false", "experiment.name=null"])
    assert cfg.data.voxel_size.nuscenes == 0.2 and cfg.train.epochs == 3 and cfg.optimizer.lr == 1
    assert cfg.data.datasets == ["nuscenes"] and cfg.model.norm.sync is False and cfg.experiment.name is None
    with pytest.raises(ConfigError, match="train.batch_size"):
        apply_overrides(cfg, ["train.batch_size=0.5"])
    with pytest.raises(ConfigError, match="model.norm.sync"):
        apply_overrides(cfg, ["model.norm.sync=3"])
    with pytest.raises(ConfigError, match="key.path=value"):
        apply_overrides(cfg, ["train.epochs"])


def test_unknown_keys_are_named_with_suggestions():
    cfg = load_config("base")
    with pytest.raises(ConfigKeyError) as err:
        apply_overrides(cfg, ["data.voxel_sze.nuscenes=0.1"])
    assert err.value.key == "data.voxel_sze" and "data.voxel_size" in str(err.value)
    with pytest.raises(ConfigKeyError, match="'trian'"):
        apply_overrides(cfg, ["trian.epochs=1"])
    with pytest.raises(ConfigKeyError, match="not a section"):
        apply_overrides(cfg, ["train.epochs.max=1"])
    added = apply_overrides(cfg, ["+train.my_flag=true", "+extra.nested.value=2"])
    assert added.train.my_flag is True and added.extra.nested.value == 2


def test_inheritance_from_files(tmp_path):
    (tmp_path / "parent.yaml").write_text("_base_: m3net-data\ntrain:\n  epochs: 7\n")
    (tmp_path / "child.yaml").write_text("_base_: parent.yaml\ntrain:\n  batch_size: 2\n+notes: hello\n")
    cfg = load_config(tmp_path / "child.yaml", ["train.epochs=9"])
    assert cfg.train.epochs == 9 and cfg.train.batch_size == 2 and cfg.notes == "hello"
    assert cfg.model.norm.type == "decoupled"  # from m3net-data, two levels up
    (tmp_path / "typo.yaml").write_text("_base_: base\ntrain:\n  epohcs: 3\n")
    with pytest.raises(ConfigKeyError, match="train.epohcs"):
        load_config(tmp_path / "typo.yaml")
    (tmp_path / "a.yaml").write_text("_base_: b.yaml\n")
    (tmp_path / "b.yaml").write_text("_base_: a.yaml\n")
    with pytest.raises(ConfigError, match="cyclic"):
        load_config(tmp_path / "a.yaml")
    with pytest.raises(ConfigError, match="unknown config preset"):
        load_config("no-such-preset")


def test_saved_config_round_trips(tmp_path):
    cfg = load_config("naive-joint", ["train.epochs=2"])
    save_config(cfg, tmp_path / "config.yaml")
    assert yaml.safe_load((tmp_path / "config.yaml").read_text()) == cfg.to_dict()
    again = load_config(tmp_path / "config.yaml")
    assert again.to_dict() == cfg.to_dict()


def test_cli_reports_bad_keys(capsys):
    from m3net.cli.train import main

    with pytest.raises(SystemExit) as exit_info:
        main(["data.voxel_sze.nuscenes=0.1"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "data.voxel_sze" in err and "Traceback" not in err
    assert main(["--list-presets"]) == 0
    assert "m3net-data" in capsys.readouterr().out


# ------------------------------------------------------------------------------------- the schema
@pytest.mark.parametrize("key, value, expected", [
    ("train.iters_per_epoch", "0", "an integer >= 1, or null"),
    ("train.epochs", "0", "an integer >= 1"),
    ("train.epochs", "-3", "an integer >= 1"),
    ("train.batch_size", "0", "an integer >= 1"),
    ("eval.batch_size", "-1", "an integer >= 1"),
    ("data.num_workers", "-1", "an integer >= 0"),
    ("optimizer.lr", "0", "a number > 0"),
    ("loss.label_smoothing", "1.0", "a number >= 0 and < 1"),
    ("data.voxel_size.nuscenes", "[0.1, 0.1]", "a number > 0 or [sx, sy, sz]"),
    ("data.point_range.waymo", "[0, 0, 0, 0, 1, 1]", "each min < max"),
    ("eval.tta.flips", "[none, z]", "one of none, x, y, xy"),
    ("model.norm.type", "groupnorm", "one of batchnorm, decoupled"),
    ("experiment.device", "gpu", "auto, cpu, cuda or cuda:<index>"),
    ("train.epochs", "'5'", "an integer >= 1"),
])
def test_bad_values_are_refused_the_same_in_files_and_overrides(key, value, expected, tmp_path):
    with pytest.raises(ConfigError) as from_override:
        load_config("quickstart", [f"{key}={value}"])
    *sections, leaf = key.split(".")
    text = "_base_: quickstart\n" + "".join(f"{'  ' * i}{part}:\n" for i, part in enumerate(sections))
    (tmp_path / "bad.yaml").write_text(text + f"{'  ' * len(sections)}{leaf}: {value}\n")
    with pytest.raises(ConfigError) as from_file:
        load_config(tmp_path / "bad.yaml")
    assert str(from_override.value) == str(from_file.value)
    assert str(from_file.value).startswith(f"config key '{key}' expects ") and expected in str(from_file.value)


def test_valid_overrides_of_file_values_are_accepted(tmp_path):
    # a file value of one numeric type must not make a valid override of the other type fail, either way
    (tmp_path / "lr.yaml").write_text("_base_: base\noptimizer:\n  lr: 1\ntrain:\n  grad_clip: 5\n")
    cfg = load_config(tmp_path / "lr.yaml", ["optimizer.lr=0.0005", "train.grad_clip=null", "train.iters_per_epoch=7"])
    assert cfg.optimizer.lr == 0.0005 and cfg.train.grad_clip is None and cfg.train.iters_per_epoch == 7
    # YAML 1.2 floats: 1e-3 is a number, in files and on the command line
    (tmp_path / "sci.yaml").write_text("_base_: base\noptimizer:\n  lr: 2e-3\n")
    assert load_config(tmp_path / "sci.yaml", ["optimizer.weight_decay=1e-4"]).optimizer.weight_decay == pytest.approx(1e-4)
    assert load_config(tmp_path / "sci.yaml").optimizer.lr == pytest.approx(2e-3)
    assert load_config("base", ["data.voxel_size=0.2"]).data.voxel_size == 0.2  # one value for every dataset


def test_the_whole_resolved_config_is_validated(tmp_path):
    from m3net.config import config_from_dict, validate_config

    data = load_config("quickstart").to_dict()
    data["train"]["batch_size"] = 0
    with pytest.raises(ConfigError, match="config key 'train.batch_size' expects an integer >= 1, got 0"):
        config_from_dict(data)  # e.g. a config stored in a checkpoint, edited by hand
    del data["train"]["batch_size"]
    with pytest.raises(ConfigError, match="missing key.*'train.batch_size'"):
        validate_config(data)
    (tmp_path / "standalone.yaml").write_text("train:\n  epochs: 3\n")  # no _base_: most keys missing
    with pytest.raises(ConfigError, match="missing key.*_base_: base"):
        load_config(tmp_path / "standalone.yaml")
    assert load_config("base", ["+notes.anything=[1, 'x']"]).notes.anything == [1, "x"]  # added keys are the user's


def test_cli_refuses_a_bad_schedule_before_any_run_folder(tmp_path, capsys):
    from m3net.cli.train import main

    for override in ("train.epochs=0", "train.iters_per_epoch=0", "train.batch_size=0"):
        with pytest.raises(SystemExit) as exit_info:
            main([override, f"experiment.output_dir={tmp_path}"])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"m3net-train: error: config key '{override.split('=')[0]}' expects an integer >= 1")
        assert "\n" not in err and not any(tmp_path.iterdir())  # no run folder, no best.pt


def test_a_per_dataset_mapping_without_the_space_after_the_colon_is_refused():
    """`{semantickitti:0.5}` is YAML for the key 'semantickitti:0.5' with no value: refused, with the fix."""
    from m3net.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=r"data.voxel_size: the dataset name 'semantickitti:0.5' holds a ':'; "
                                          r"write \{semantickitti: 0.5\}"):
        load_config("quickstart", ["data.voxel_size={semantickitti:0.5}"])
    cfg = load_config("quickstart", ["data.voxel_size={semantickitti: 0.5}"])
    assert cfg.data.voxel_size["semantickitti"] == 0.5
