"""Hostile inputs, second round: outputs never leave their folder, links are not followed, nothing
is scored or written silently wrong, and every bad input is one ``prog: error:`` line (exit 2)."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from m3net.data.scan import DataFormatError


@pytest.fixture(scope="module")
def run(tiny_run):
    from m3net.engine import load_run

    return load_run(tiny_run / "checkpoints" / "last.pt")


def _copy_root(run, name: str, dest: Path) -> Path:
    """A private copy of the tiny run's synthetic ``name`` root (to damage)."""
    root = Path(run.setup.reader(name, "val").root)
    shutil.copytree(root, dest, symlinks=True)
    return dest


def _error_line(capsys, call) -> str:
    """Run ``call()`` (a CLI main), expect exit 2 with exactly one ``error:`` line on stderr; return it."""
    with pytest.raises(SystemExit) as exit_info:
        code = call()
        raise SystemExit(code)
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2, err
    assert err and "error:" in err[-1] and "Traceback" not in "\n".join(err), err
    return err[-1]


def _nuscenes_table(root: Path, name: str) -> tuple[Path, list]:
    path = next(root.glob(f"v1.0-*/{name}.json"))
    return path, json.loads(path.read_text())


# ------------------------------------------------------------------ 1. tokens in output paths
@pytest.mark.parametrize("token", ["../../../../{tmp}/pwn", "/{tmp}/pwn", "", {"a": 1}])
def test_a_nuscenes_token_never_leaves_the_output_folder(run, tiny_run, tmp_path, capsys, token):
    from m3net.cli.predict import main

    root = _copy_root(run, "nuscenes", tmp_path / "nus")
    path, rows = _nuscenes_table(root, "sample_data")
    escape = tmp_path / "escape"
    escape.mkdir()
    bad = token.format(tmp=str(escape).lstrip("/")) if isinstance(token, str) else token
    for row in rows:
        if row["is_key_frame"] and "LIDAR_TOP" in row["filename"]:
            row["token"] = bad
    path.write_text(json.dumps(rows))
    line = _error_line(capsys, lambda: main([str(tiny_run), str(root), "--dataset", "nuscenes", "--split", "val",
                                             "--out", str(tmp_path / "out"), "--no-progress"]))
    assert "sample_data.json" in line and "token" in line
    assert not list(escape.rglob("*")) and not list(Path("/").glob("pwn*"))


def test_the_submission_layout_refuses_a_token_that_is_a_path(tmp_path):
    from m3net._safe_io import UnsafePathError
    from m3net.data.datasets import FrameKey
    from m3net.engine.batch_predict import SubmissionLayout

    layout = SubmissionLayout("nuscenes", tmp_path, split="val")
    assert layout.job(0, FrameKey("ab12", "ab12")).semantic == tmp_path / "lidarseg" / "val" / "ab12_lidarseg.bin"
    for token in ("../x", "/etc/x", "..", "a/b"):
        with pytest.raises(UnsafePathError):
            layout.job(0, FrameKey(token, token))


# ----------------------------------------------------------- 2. cache manifest keys escaping
def test_a_feature_cache_manifest_key_cannot_escape_the_cache(tmp_path, capsys):
    from m3net.cli.cache_features import main
    from m3net.data.synthetic import generate

    generate(tmp_path / "syn", datasets=["nuscenes"], num_train=1, num_val=0, seed=0)
    dataset_root = tmp_path / "syn" / "nuscenes"
    cache = tmp_path / "deep" / "er" / "cache"
    args = ["images", "data.datasets=[nuscenes]", f"data.roots.nuscenes={dataset_root}",
            "model.image_encoder.input_hw=[64, 112]", "--splits", "train", "--out", str(cache), "--quiet", "--limit", "1"]
    assert main(args) == 0
    capsys.readouterr()
    manifest = json.loads((cache / "manifest.json").read_text())
    manifest["sources"] = {"../../escape": str(dataset_root.resolve())}
    (cache / "manifest.json").write_text(json.dumps(manifest))
    shutil.rmtree(cache / "nuscenes")
    line = _error_line(capsys, lambda: main(args))
    assert "manifest.json" in line and "../../escape" in line
    assert not (tmp_path / "deep" / "escape").exists()


def test_a_feature_cache_manifest_with_a_bad_shape_is_one_error(tmp_path):
    from m3net.data.feature_cache import FeatureCache, FeatureCacheError

    (tmp_path / "manifest.json").write_text(json.dumps({"feature_shape": [16, 4], "fingerprint": "x", "sources": {}}))
    with pytest.raises(FeatureCacheError, match="3 positive sizes"):
        FeatureCache(tmp_path, "x")


# ------------------------------------------------------------ 3. run-folder files and links
def test_run_folder_files_are_never_written_through_links(tmp_path):
    from m3net._safe_io import UnsafePathError, append_nofollow
    from m3net.engine.run_dir import LOCK_FILE, RunDirError, RunDirLock

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / LOCK_FILE).symlink_to(victim)
    with pytest.raises(RunDirError, match="symbolic link"):
        RunDirLock(run_dir).acquire(log=lambda m: None)
    assert victim.read_text() == "precious\n"
    (run_dir / LOCK_FILE).unlink()
    (run_dir / LOCK_FILE).mkdir()
    with pytest.raises(RunDirError, match="directory"):
        RunDirLock(run_dir).acquire(log=lambda m: None)
    (run_dir / "train.log").symlink_to(victim)
    with pytest.raises(UnsafePathError, match="symbolic link"):
        append_nofollow(run_dir / "train.log", "a line\n")
    assert victim.read_text() == "precious\n"
    append_nofollow(run_dir / "metrics.jsonl", "{}\n")
    append_nofollow(run_dir / "metrics.jsonl", "{}\n")
    assert (run_dir / "metrics.jsonl").read_text() == "{}\n{}\n"


@pytest.mark.parametrize("planted", ["train.log", "metrics.jsonl", "run.lock"])
def test_training_into_a_folder_with_a_planted_link_is_one_error(tiny_overrides, tmp_path, capsys, planted):
    from m3net.cli.train import main

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / planted).symlink_to(victim)
    line = _error_line(capsys, lambda: main(["--run-dir", str(run_dir), *tiny_overrides,
                                             "model.backbone.name=point_mlp", "model.backbone.channels=[16, 16]"]))
    assert planted in line and "symbolic link" in line
    assert victim.read_text() == "precious\n"


# ----------------------------------------------------------------- 12-13. refused resumes
def test_a_refused_resume_leaves_the_run_folder_untouched(tiny_run, tmp_path, capsys):
    from m3net.cli.train import main

    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}
    line = _error_line(capsys, lambda: main(["--resume", str(run_dir), "model.backbone.channels=[32, 32]"]))
    assert "last.pt" in line and "size mismatch" in line
    after = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}
    assert after == before  # config.yaml, train.log, metrics.jsonl as they were
    line = _error_line(capsys, lambda: main(["--resume", str(run_dir), "train.epochs=3"]))
    assert "train.epochs" in line and "keeps its schedule" in line
    assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()} == before


def test_eval_with_other_model_shapes_or_without_weights_is_one_error(tiny_run, tmp_path, capsys):
    from m3net.cli.evaluate import main
    from m3net.engine.checkpoint import load_checkpoint, save_checkpoint

    line = _error_line(capsys, lambda: main([str(tiny_run), "model.backbone.channels=[32, 32]"]))
    assert "size mismatch" in line
    state = load_checkpoint(tiny_run / "checkpoints" / "last.pt")
    del state["model"]
    save_checkpoint({k: v for k, v in state.items() if k != "m3net_checksum"}, tmp_path / "no-model.pt")
    line = _error_line(capsys, lambda: main([str(tmp_path / "no-model.pt")]))
    assert "no-model.pt" in line and "not an m3net training checkpoint" in line


# ------------------------------------------------------------------- 11. metrics after resume
def test_a_resumed_run_lists_every_step_once(tiny_run, tmp_path, capsys):
    from m3net.cli.train import main

    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    metrics = run_dir / "metrics.jsonl"
    with metrics.open("a") as handle:  # a kill after this record, before its step's checkpoint; then a cut line
        handle.write(json.dumps({"type": "train", "step": 99, "epoch": 0, "loss": 1.0}) + "\n" + '{"type": "tr')
    assert main(["--resume", str(run_dir)]) == 0  # a finished run: only the final validation is redone
    capsys.readouterr()
    records = [json.loads(line) for line in metrics.read_text().splitlines()]
    keys = [(r["type"], r["step"]) for r in records]
    assert len(keys) == len(set(keys)), keys
    assert ("val", 2) in keys and all(step <= 2 for _, step in keys)


# ------------------------------------------------------- 5, 18. nuScenes tables that lie
@pytest.mark.parametrize("mutation,match", [
    (lambda t: t.update(category=[{"token": "c", "name": "noise", "index": -1}]), r"'index' must be an integer 0\.\.255"),
    (lambda t: t.update(category=[{"token": "c", "name": "noise", "index": 10 ** 12}]), r"'index' must be an integer 0\.\.255"),
    (lambda t: t.update(category=[{"token": "c", "name": "noise", "index": 0},
                                  {"token": "d", "name": "animal", "index": 0}]), r"category index 0 is used twice"),
    (lambda t: t["sample"][0].update(timestamp="abc"), r"sample\.json: record 's0': timestamp must be a number"),
    (lambda t: t["sample"][0].update(token={"a": 1}), r"sample\.json: .*token must be a plain string"),
    (lambda t: t["sample_data"][0].update(token="../../x"), r"sample_data\.json: .*token must be a plain string"),
])
def test_nuscenes_tables_that_would_relabel_or_crash_are_refused(tmp_path, mutation, match):
    from test_readers import assert_nuscenes_tables_refused

    assert_nuscenes_tables_refused(tmp_path, mutation, match)


# -------------------------------------------------------- 4. a missing label is not "unlabelled"
def test_a_missing_label_file_in_a_labelled_sequence_is_an_error(tmp_path):
    from test_readers import _kitti_frame

    from m3net.data.datasets import build_dataset

    seq = _kitti_frame(tmp_path)
    (seq / "labels" / "000000.label").unlink()
    with pytest.raises(DataFormatError, match=r"labels/000000\.label: missing label file of 000000\.bin"):
        build_dataset("semantickitti", tmp_path, "train")[0]
    (seq / "labels").rmdir()  # a test split: no labels folder at all, the scan is simply unlabelled
    assert build_dataset("semantickitti", tmp_path, "train")[0].semantic is None


# -------------------------------------------- 6. folder entries that are not scans are named
def test_a_folder_with_bin_entries_that_are_not_files_is_refused_by_name(run, tmp_path):
    from m3net.engine.batch_predict import plan_inputs

    velodyne = next(Path(run.setup.reader("semantickitti", "val").root).glob("sequences/*/velodyne"))
    folder = tmp_path / "scans"
    folder.mkdir()
    shutil.copy(next(velodyne.glob("*.bin")), folder / "000000.bin")
    assert len(plan_inputs("semantickitti", folder, tmp_path / "out").jobs) == 1
    (folder / "a_dir.bin").mkdir()
    (folder / "broken.bin").symlink_to(tmp_path / "nowhere")
    os.mkfifo(folder / "fifo.bin")
    (folder / "zero.bin").symlink_to("/dev/zero")
    with pytest.raises(DataFormatError, match=r"4 of its 5 \.bin entries are not regular files \(a_dir\.bin, broken\.bin, "
                                              r"fifo\.bin, zero\.bin\)"):
        plan_inputs("semantickitti", folder, tmp_path / "out")


# ------------------------------------------------------- 7. the text-embedding cache's content
def test_a_tampered_or_damaged_text_embedding_cache_is_refused(tmp_path, monkeypatch):
    import io

    import m3net.models.encoders.build as build
    from test_feature_cache import HashingText

    from m3net.models.encoders import TextCacheError, class_text_embeddings
    from m3net.models.encoders.text_embeddings import read_class_embeddings

    encoder = HashingText("sha-one")
    monkeypatch.setattr(build, "text_encoder_fingerprint", lambda cfg: encoder.fingerprint)
    classes = [("car", ["car"]), ("person", ["person"]), ("road", ["road"])]
    path = class_text_embeddings({"name": "minilm", "cache_dir": str(tmp_path)}, classes, encoder=encoder,
                                 log=lambda m: None).path
    good = dict(np.load(path, allow_pickle=False))
    read_class_embeddings(path)

    def rewrite(**arrays):
        buffer = io.BytesIO()
        np.savez(buffer, **{**good, **arrays})
        path.write_bytes(buffer.getvalue())

    rows = good["embeddings"]
    for altered, match in [(rows[[1, 0, 2]], "checksum"), (np.zeros_like(rows), "unit vectors"),
                           (np.full_like(rows, 1e30), "unit vectors")]:
        rewrite(embeddings=altered)
        with pytest.raises(TextCacheError, match=match):
            read_class_embeddings(path)
    rewrite()
    raw = path.read_bytes()
    for damaged in (raw[: len(raw) // 2], b""):
        path.write_bytes(damaged)
        with pytest.raises(TextCacheError, match="not a readable m3net text-embedding cache"):
            read_class_embeddings(path)


def test_the_shipped_text_cache_carries_its_checksum():
    from m3net.models.encoders.text_embeddings import read_class_embeddings

    for path in (Path(__file__).resolve().parents[1] / "text_cache").glob("*.npz"):
        meta = json.loads(str(np.load(path, allow_pickle=False)["meta"]))
        assert meta.get("sha256", "").startswith("sha256:"), path
        read_class_embeddings(path)


# ---------------------------------------------------------------- 8. cached image features
def test_cached_image_features_with_nan_or_inf_are_refused_by_file(tmp_path):
    from test_feature_cache import HW, FakeReader

    from m3net.data.feature_cache import FeatureCache, build_feature_cache
    from m3net.models.encoders import build_image_encoder

    encoder = build_image_encoder({"name": "standin", "input_hw": HW, "patch": 8})
    reader = FakeReader(tmp_path / "data", frames=1)
    cache = FeatureCache.create(tmp_path / "cache", encoder)
    build_feature_cache(reader, "fake", reader.root, encoder, cache, progress=False, log=lambda m: None)
    target = cache.path_for(reader.paths[0])
    clean = np.array(cache.load(reader.paths[0]))
    for bad in (np.nan, np.inf):
        features = clean.copy()
        features[0, 0, 0] = bad
        np.save(target, features)
        with pytest.raises(DataFormatError, match=rf"{target.name}.*NaN/inf"):
            cache.load(reader.paths[0])


# --------------------------------------------------------------- 9. open-vocabulary inputs
def test_class_names_with_line_breaks_are_refused():
    from m3net.models.encoders import parse_class_list

    for spec in ("road\nsidewalk, car", {"car": ["a\rb"]}, ["tree\x00"]):
        with pytest.raises(ValueError, match="line breaks or control characters"):
            parse_class_list(spec)


def test_open_vocabulary_refusals_come_before_any_text_is_embedded(run, tiny_run, tmp_path, capsys, monkeypatch):
    import m3net.models.encoders as encoders
    from m3net.cli import predict

    embedded = []
    monkeypatch.setattr(encoders, "open_vocabulary_embeddings", lambda *a, **k: embedded.append(a))
    scan_file = run.setup.reader("semantickitti", "val")[0].source
    base = [str(tiny_run), scan_file, "--dataset", "semantickitti", "--classes", "road, car", "--out", str(tmp_path)]
    assert predict.main(base) == 2  # a linear-head model
    assert "needs a model trained with the text classifier" in capsys.readouterr().err
    assert predict.main([*base, "--html"]) == 2
    assert "--html / --labels are not available with --classes" in capsys.readouterr().err
    assert embedded == [] and not list(tmp_path.iterdir())


# ----------------------------------------------------- 10, 17. argument values checked first
@pytest.mark.parametrize("prog,argv,match", [
    ("corrupt", ["semantickitti", "ROOT", "OUT", "--max-scans", "-1"], "--max-scans: must be at least 1"),
    ("corrupt", ["semantickitti", "ROOT", "OUT", "--max-scans", "0"], "--max-scans: must be at least 1"),
    ("predict", ["CKPT", "ROOT", "--dataset", "semantickitti", "--workers", "-1"], "--workers: must be at least 0"),
    ("predict", ["CKPT", "ROOT", "--dataset", "semantickitti", "--batch-size", "0"], "--batch-size: must be at least 1"),
    ("predict", ["CKPT", "ROOT", "--dataset", "semantickitti", "--bev-resolution", "0"], "--bev-resolution: must be a positive"),
    ("predict", ["CKPT", "ROOT", "--dataset", "semantickitti", "--bev-extent", "-5"], "--bev-extent: must be a positive"),
    ("predict", ["CKPT", "ROOT", "--dataset", "semantickitti", "--bev-extent", "nan"], "--bev-extent: must be a positive"),
    ("predict", ["CKPT", "ROOT", "--dataset", "semantickitti", "--bev-extent", "1e6"], "2e\\+07-pixel-wide image"),
    ("view", ["SCAN", "--dataset", "semantickitti", "--max-points", "0"], "--max-points: must be at least 1"),
    ("synth", ["OUT", "--num-train", "0"], "--num-train: must be at least 1"),
    ("cache_features", ["images", "--limit", "-3"], "--limit: must be at least 1"),
])
def test_bad_argument_values_are_one_error_before_any_work(tmp_path, capsys, prog, argv, match):
    import importlib

    main = importlib.import_module(f"m3net.cli.{prog}").main
    argv = [str(tmp_path / a) if a.isupper() else a for a in argv]
    line = _error_line(capsys, lambda: main(argv))
    assert __import__("re").search(match, line), line
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------ 14. points beyond the voxel grid
def test_points_beyond_the_voxel_grid_are_labelled_and_counted(run, tiny_run, tmp_path, capsys):
    from m3net.cli.predict import main

    source = Path(run.setup.reader("semantickitti", "val")[0].source)
    points = np.fromfile(source, dtype=np.float32).reshape(-1, 4)
    far = np.array([[1e30, 0, 0, 0.5], [0, -2e4, 1, 0.5], [3e4, 3e4, -3e4, 0.1]], np.float32)
    scan = tmp_path / "000000.bin"
    np.concatenate([points, far]).tofile(scan)
    assert main([str(tiny_run), str(scan), "--dataset", "semantickitti", "--out", str(tmp_path / "out"), "--no-png"]) == 0
    labels = np.fromfile(tmp_path / "out" / "000000.label", dtype=np.uint32)
    assert labels.shape[0] == points.shape[0] + 3
    out = capsys.readouterr().out
    assert "lie outside the training clip box" in out


def test_evaluating_a_scan_with_points_beyond_the_voxel_grid_scores_them(run, tiny_run, tmp_path, capsys):
    """m3net-eval reads scans through the dataset pipeline, not prediction's: far points there are
    clamped onto the grid too, and scored (labelled road, they add to the scored points)."""
    from m3net.cli.evaluate import main

    root = _copy_root(run, "semantickitti", tmp_path / "kitti")

    def scored_points() -> int:
        assert main([str(tiny_run), f"data.roots.semantickitti={root}", "--datasets", "semantickitti",
                     "--out", str(tmp_path / "eval"), "--json", str(tmp_path / "scores.json"), "--no-confusion",
                     "--no-progress"]) == 0
        return json.loads((tmp_path / "scores.json").read_text())["datasets"]["semantickitti"]["num_points"]

    before = scored_points()
    far = np.array([[1e30, 0, 0, 0.5], [0, -2e4, 1, 0.5], [3e4, 3e4, -3e4, 0.1]], np.float32)
    for scan in root.glob("sequences/*/velodyne/*.bin"):
        label = scan.parent.parent / "labels" / (scan.stem + ".label")
        if label.exists():
            np.concatenate([np.fromfile(scan, dtype=np.float32).reshape(-1, 4), far]).tofile(scan)
            np.concatenate([np.fromfile(label, dtype=np.uint32), np.full(3, 40, np.uint32)]).tofile(label)  # road
    added = scored_points() - before
    assert added > 0 and added % len(far) == 0, added


# ------------------------------------------------------------------ 15. operating-system errors
def test_unwritable_outputs_are_one_line_naming_the_path(run, tiny_run, tmp_path, capsys):
    from m3net.cli import predict, synth, view

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    scan = run.setup.reader("semantickitti", "val")[0].source
    for call in (lambda: predict.main([str(tiny_run), scan, "--dataset", "semantickitti", "--out", str(blocker / "out")]),
                 lambda: synth.main([str(blocker / "syn"), "--datasets", "semantickitti", "--num-train", "1",
                                     "--num-val", "0", "--no-images", "--quiet"]),
                 lambda: view.main([scan, "--dataset", "semantickitti", "--out", str(blocker / "v.html")])):
        line = _error_line(capsys, call)
        assert str(blocker) in line and ("Not a directory" in line or "File exists" in line), line


@pytest.mark.parametrize("prog", ["train", "evaluate", "corrupt", "cache_features", "viz"])
def test_every_other_command_writing_under_a_file_is_one_line_naming_the_path(run, tiny_run, tiny_overrides, tmp_path,
                                                                             capsys, prog):
    """The commands the test above does not drive, each with a valid job whose output folder lies
    under a plain file (what a read-only folder is to root, who may write anywhere else)."""
    import importlib

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    kitti = str(run.setup.reader("semantickitti", "val").root)
    nuscenes = str(run.setup.reader("nuscenes", "val").root)
    point_mlp = ["model.backbone.name=point_mlp", "model.backbone.channels=[16, 16]"]
    argv = {
        "train": ["--run-dir", str(blocker / "run"), *tiny_overrides, *point_mlp],
        "evaluate": [str(tiny_run), "--datasets", "semantickitti", "--out", str(blocker / "eval"), "--no-progress"],
        "corrupt": ["semantickitti", kitti, str(blocker / "c"), "--max-scans", "1", "--corruptions", "fog",
                    "--severities", "light", "--quiet"],
        "cache_features": ["images", "data.datasets=[nuscenes]", f"data.roots.nuscenes={nuscenes}",
                           "model.image_encoder.input_hw=[64, 112]", "--splits", "train", "--out", str(blocker / "cache"),
                           "--quiet", "--limit", "1"],
        "viz": ["pca", "--config", "quickstart", *tiny_overrides, "--out", str(blocker / "f.png"), "--batches", "1",
                "--max-per-dataset", "20"],
    }[prog]
    main = importlib.import_module(f"m3net.cli.{prog}").main
    line = _error_line(capsys, lambda: main(argv))
    assert str(blocker) in line and ("Not a directory" in line or "File exists" in line), line


def test_a_permission_error_says_the_folder_is_not_writable(tmp_path):
    import errno

    from m3net.cli._errors import describe_os_error

    for code in (errno.EACCES, errno.EROFS):
        line = describe_os_error(OSError(code, os.strerror(code), str(tmp_path / "out")))
        assert line.startswith(f"{tmp_path / 'out'}: {os.strerror(code)}") and "not writable" in line, line


def test_a_checkpoint_write_that_fails_says_the_disk_is_full(tmp_path, monkeypatch):
    import errno
    import shutil as shutil_module

    from m3net.cli._errors import describe_os_error
    from m3net.engine.checkpoint import save_checkpoint

    def torch_save_on_a_full_disk(obj, handle):
        handle.write(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:778] . unexpected pos 64 vs 0")

    monkeypatch.setattr(torch, "save", torch_save_on_a_full_disk)
    monkeypatch.setattr(shutil_module, "disk_usage", lambda path: shutil_module._ntuple_diskusage(100, 100, 0))
    with pytest.raises(OSError) as info:
        save_checkpoint({"model": {}}, tmp_path / "last.pt")
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(tmp_path / "last.pt")
    assert describe_os_error(info.value) == f"{tmp_path / 'last.pt'}: no space left on the disk (free some space, or write elsewhere)"
    assert list(tmp_path.iterdir()) == []  # no partial file, no temp file


# ------------------------------------------------------------- 16. config values that fail later
@pytest.mark.parametrize("override,match", [
    ("data.features=[x, y, z, color]", "'data.features' expects .* x, y, z, intensity or feat<k>"),
    ("data.features=[x, y, z]", "'model.backbone.in_channels' \\(4\\) and 'data.features'"),
    ("data.voxel_size.semantickitti=1e-9", "'data.voxel_size.semantickitti' expects .* at least 0.005"),
    ("train.batch_size=1000000000000", "'train.batch_size' expects at most 65536 scans per step"),
    ("experiment.seed=100000000000000000000000", "'experiment.seed' expects an integer >= 0 and < 2\\^32"),
    ("model.backbone.channels=[16, 16]", "'model.backbone.channels' \\(2 entries\\) and 'model.backbone.layers' \\(8"),
])
def test_config_values_that_would_fail_later_are_refused_before_the_run_folder(tmp_path, capsys, override, match):
    from m3net.cli.train import main

    line = _error_line(capsys, lambda: main([override, f"experiment.output_dir={tmp_path / 'runs'}"]))
    assert __import__("re").search(match, line), line
    assert not (tmp_path / "runs").exists()


def test_a_yaml_alias_bomb_or_a_self_referencing_alias_is_refused_at_once(tmp_path, capsys):
    from m3net.cli.train import main

    rows = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    rows += [f"a{k}: &a{k} [{', '.join([f'*a{k - 1}'] * 9)}]" for k in range(1, 9)]
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("_base_: base\n" + "\n".join(rows) + "\n")
    line = _error_line(capsys, lambda: main(["--config", str(bomb), "--print-config"]))
    assert "bomb.yaml" in line and "anchors and aliases" in line
    loop = tmp_path / "loop.yaml"
    loop.write_text("_base_: base\nx: &a [1, *a]\n")
    line = _error_line(capsys, lambda: main(["--config", str(loop), "--print-config"]))
    assert "loop.yaml" in line and "contains it" in line


# ------------------------------------------------------------------ 19. the HTML viewer's page
def test_viewer_pages_for_odd_scan_names_are_valid_and_written_whole(run, tiny_run, tmp_path, capsys):
    from m3net.cli import predict, view
    from m3net.viz import write_scan_html

    points = np.random.default_rng(0).normal(size=(50, 3))
    classes = np.zeros(50, dtype=np.int64)
    odd = os.fsdecode(b"scan-\xff\xfe")  # a file name that is not UTF-8
    page = write_scan_html(points, classes, ["road"], np.array([[1, 2, 3]]), path=tmp_path / "a.html", title=odd)
    text = page.read_text(encoding="utf-8")
    assert "scan-\\udcff\\udcfe" in text.split("<title>", 1)[1].split("</title>", 1)[0]
    page = write_scan_html(points, classes, ["road"], np.array([[1, 2, 3]]), path=tmp_path / "b.html",
                           title="__M3NET_DATA__.bin")
    title = page.read_text(encoding="utf-8").split("<title>", 1)[1].split("</title>", 1)[0]
    assert "__M3NET_DATA__.bin" in title and "positions" not in title
    # m3net-view on a scan file whose name is not UTF-8
    scan = tmp_path / os.fsdecode(b"\xff000000.bin")
    np.concatenate([points, np.zeros((50, 1))], axis=1).astype(np.float32).tofile(scan)
    assert view.main([str(scan), "--dataset", "semantickitti", "--out", str(tmp_path / "v.html")]) == 0
    assert (tmp_path / "v.html").stat().st_size > 1000 and not list(tmp_path.glob(".*tmp"))
    # m3net-predict --html on such a scan (a real one of the tiny run, renamed)
    shutil.copy(run.setup.reader("semantickitti", "val")[0].source, scan)
    assert predict.main([str(tiny_run), str(scan), "--dataset", "semantickitti", "--out", str(tmp_path / "pred"),
                         "--html", "--no-png", "--no-progress"]) == 0
    pages = list((tmp_path / "pred").glob("*_view.html"))
    assert len(pages) == 1 and os.fsencode(pages[0].name).startswith(b"\xff000000")
    assert "\\udcff000000.bin" in pages[0].read_text(encoding="utf-8").split("</title>", 1)[0]


# ------------------------------------------------------------------------- 20. atomic writes
def test_atomic_writes_follow_the_umask_and_clear_temps_of_killed_writers(tmp_path):
    from m3net._io import atomic_write_text

    previous = os.umask(0o022)
    try:
        assert atomic_write_text(tmp_path / "a.txt", "x").stat().st_mode & 0o777 == 0o644
        os.umask(0o077)
        assert atomic_write_text(tmp_path / "b.txt", "x").stat().st_mode & 0o777 == 0o600
    finally:
        os.umask(previous)
    dead = tmp_path / ".last.pt.999999999-k1.tmp"  # beyond any PID: its writer is gone
    alive = tmp_path / f".last.pt.{os.getpid()}-k2.tmp"  # a writer still running
    other = tmp_path / ".best.pt.999999999-k3.tmp"  # another file's
    for path in (dead, alive, other):
        path.write_bytes(b"partial")
    atomic_write_text(tmp_path / "last.pt", "x")
    assert not dead.exists() and alive.exists() and other.exists()


# ----------------------------------------------------------------------- 21. op argument errors
@pytest.mark.parametrize("positions,batch,match", [
    (lambda: torch.rand(4, 3), lambda: torch.zeros(4, dtype=torch.int32), "batch must be an int64 \\[N\\] tensor"),
    (lambda: torch.rand(4, 3), lambda: torch.zeros(5, dtype=torch.long), "batch must be an int64 \\[N\\] tensor"),
    (lambda: torch.rand(4, 3), lambda: torch.tensor([0, 0, -1, 0]), "batch indices must be in \\[0, 32767\\]"),
    (lambda: torch.rand(4, 3), lambda: torch.tensor([0, 0, 40000, 0]), "batch indices must be in \\[0, 32767\\]"),
    (lambda: torch.rand(4, 2), lambda: torch.zeros(4, dtype=torch.long), "positions must be a float \\[N, >=3\\]"),
    (lambda: torch.zeros(4, 3, dtype=torch.long), lambda: torch.zeros(4, dtype=torch.long), "positions must be a float"),
])
def test_grid_pool_names_the_bad_argument(positions, batch, match):
    from m3net import ops

    with pytest.raises(ValueError, match=f"grid_pool: {match}"):
        ops.grid_pool(positions(), batch(), 0.5)


@pytest.mark.parametrize("grid_size", [0.0, -1.0, float("nan"), float("inf"), "0.5", None, True])
def test_grid_pool_refuses_a_grid_size_that_is_not_a_positive_number(grid_size):
    from m3net import ops

    with pytest.raises(ValueError, match=r"^grid_pool: grid_size must be a positive finite number, got "):
        ops.grid_pool(torch.rand(4, 3), torch.zeros(4, dtype=torch.long), grid_size)



def test_grid_pool_takes_any_real_grid_size():
    from m3net import ops

    positions, batch = torch.rand(30, 3) * 4, torch.zeros(30, dtype=torch.long)
    cells = [ops.grid_pool(positions, batch, size).cluster for size in (1, 1.0, np.float32(1.0), np.int64(1))]
    assert all(torch.equal(c, cells[0]) for c in cells[1:])


def test_grid_pool_names_its_own_bad_points():
    """A NaN point is named by its own index (the per-sample minimum it poisons would otherwise blame
    another point), and a span too wide for the cell grid names grid_pool and the grid size."""
    from m3net import ops

    positions = torch.tensor([[0.0, 0.0, 0.0], [float("nan"), 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])
    batch = torch.zeros(4, dtype=torch.long)
    with pytest.raises(ValueError, match=r"^grid_pool: point 1 has a non-finite coordinate"):
        ops.grid_pool(positions, batch, 0.5)
    positions[1, 0] = 1e30
    with pytest.raises(ValueError, match=r"^grid_pool: the points of a sample span more cells of 0.5"):
        ops.grid_pool(positions, batch, 0.5)
    positions[1] = positions[2]  # the outlier moved into point 2's cell: the scan pools
    assert ops.grid_pool(positions, batch, 0.5).cluster.tolist() == [0, 1, 1, 2]


def test_resuming_from_a_checkpoint_without_training_state_is_one_error(tiny_run, tmp_path, capsys):
    from m3net.cli.train import main
    from m3net.engine.checkpoint import load_checkpoint, save_checkpoint

    state = load_checkpoint(tiny_run / "checkpoints" / "last.pt")
    for key in ("model", "trainer"):
        partial = {k: v for k, v in state.items() if k not in (key, "m3net_checksum")}
        save_checkpoint(partial, tmp_path / f"no-{key}.pt")
        line = _error_line(capsys, lambda: main(["--resume", str(tmp_path / f"no-{key}.pt")]))
        assert f"no-{key}.pt: cannot resume from it: no {key}" in line


def test_kernel_map_neighbors_refuses_table_rows_it_would_truncate():
    """The neighbour table is int32: a stored row past 2^31 - 1 is refused by name, not truncated."""
    import m3net

    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], dtype=torch.int32)
    table = m3net.ops.hash_build(coords)
    values = table.values.clone()
    values[int(torch.nonzero(values >= 0)[0])] = 2**31 + 5
    with pytest.raises(ValueError, match=r"m3net.kernel_map_neighbors: `table_values`\[\d+\] = 2147483653 is outside"):
        torch.ops.m3net.kernel_map_neighbors.default(table.keys, values, coords, 3, 1)
    nbr = torch.ops.m3net.kernel_map_neighbors.default(table.keys, table.values, coords, 3, 1)
    assert int(nbr[:, 13].min()) >= 0  # the untouched table still finds every voxel itself


def test_a_kept_float32_pair_lies_inside_the_image_as_stored():
    """u just under W in float64 rounds to W in float32: such a pair is not kept, so every kept
    pair satisfies 0 <= u < W in the dtype the caller reads."""
    import m3net

    width = 100.0
    lidar2img = torch.zeros(1, 3, 4, dtype=torch.float64)
    lidar2img[0, 0, 0] = width - 1e-6  # u = (W - 1e-6) * x / z: 99.999999 in float64, 100.0 in float32
    lidar2img[0, 1, 3] = 5.0           # v = 5 / z
    lidar2img[0, 2, 2] = 1.0           # depth = z
    points = torch.tensor([[1.0, 0.0, 1.0], [0.5, 0.0, 1.0]], dtype=torch.float32)
    hw = torch.tensor([[10, int(width)]])
    pairs = m3net.ops.project_points(points, lidar2img, hw)
    assert pairs.point_index.tolist() == [1]
    assert bool((pairs.uv[:, 0] < width).all()) and pairs.uv.dtype == torch.float32
    double = m3net.ops.project_points(points.double(), lidar2img, hw)  # float64 keeps both: 99.999999 < 100
    assert double.point_index.tolist() == [0, 1]
