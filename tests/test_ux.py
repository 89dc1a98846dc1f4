"""A newcomer's first hour: batch prediction in submission layouts, progress, Ctrl-C, presets, provenance."""
from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import realdata_path

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------- progress
def test_progress_plain_lines_when_not_a_terminal(monkeypatch):
    from m3net._progress import format_seconds, progress, progress_mode

    monkeypatch.delenv("M3NET_PROGRESS", raising=False)
    stream = io.StringIO()  # not a TTY
    assert progress_mode(stream) == "plain" and progress_mode(stream, enabled=False) == "off"
    assert list(progress(range(20), desc="eval x", stream=stream, unit="batches")) == list(range(20))
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    assert len(lines) == 10  # every 10 %
    assert lines[0].startswith("eval x: 2/20 batches (10%)") and "ETA" in lines[0]
    assert lines[-1].startswith("eval x: 20/20 batches (100%)") and "ETA" not in lines[-1]
    monkeypatch.setenv("M3NET_PROGRESS", "off")
    quiet = io.StringIO()
    assert list(progress([1, 2], stream=quiet)) == [1, 2] and quiet.getvalue() == ""
    assert (format_seconds(42), format_seconds(185), format_seconds(7620)) == ("42 s", "3 min 05 s", "2 h 07 min")


# ---------------------------------------------------------------------------------------- presets
def test_list_presets_one_line_description_each_without_base(capsys):
    from m3net.cli.train import main
    from m3net.config import list_presets

    assert main(["--list-presets"]) == 0
    lines = capsys.readouterr().out.splitlines()
    listed = {line.split()[0]: line.split(None, 1)[1] for line in lines[:-1]}
    assert set(listed) == set(list_presets()) - {"base"}
    for name, text in listed.items():
        assert text != "(no description)" and len(text) > 20, name
    assert "SYNTHETIC" in listed["quickstart"]


# ------------------------------------------------------------------------------ batch prediction
@pytest.fixture(scope="module")
def run(tiny_run):
    from m3net.engine import load_run

    return load_run(tiny_run / "checkpoints" / "last.pt")


def _synthetic_root(run, name):
    return Path(run.setup.reader(name, "val").root)


def test_batch_prediction_semantickitti_sequence_layout_and_resume(run, tiny_run, tmp_path):
    from m3net.engine.batch_predict import plan_inputs, predict_jobs

    kitti_root = _synthetic_root(run, "semantickitti")
    reader = run.setup.reader("semantickitti", "train")  # 3 scans
    sequence = reader.frames[0][1]
    velodyne = kitti_root / "sequences" / sequence / "velodyne"
    out = tmp_path / "sub"
    # sequences/XX and sequences/XX/velodyne are the same input
    for folder in (velodyne.parent, velodyne):
        plan = plan_inputs("semantickitti", folder, out)
        assert plan.description.startswith(f"sequence {sequence} folder")
    scans = sorted(velodyne.glob("*.bin"))
    assert [job.semantic for job in plan.jobs] == [out / "sequences" / sequence / "predictions" / f"{p.stem}.label" for p in scans]
    ckpt = tiny_run / "checkpoints" / "last.pt"
    result = predict_jobs(run.predictor, plan, ckpt, show_progress=False)
    assert (result.written, result.skipped) == (len(scans), 0)
    label_map = reader.label_map
    for job, scan_file in zip(plan.jobs, scans):
        raw = np.fromfile(job.semantic, dtype=np.uint32)
        assert raw.shape[0] == os.path.getsize(scan_file) // 16
        assert (raw >> 16 == 0).all() and (label_map.map(raw & 0xFFFF) >= 0).all()
    # the same predictions as one scan at a time through the Predictor
    expected = run.predictor.predict_scan(reader[0])
    assert np.array_equal(label_map.map(np.fromfile(plan.jobs[0].semantic, dtype=np.uint32) & 0xFFFF), expected)
    # resumable: a rerun skips everything; a deleted file is redone, alone
    stamp = plan.jobs[0].semantic.stat().st_mtime_ns
    again = predict_jobs(run.predictor, plan, ckpt, show_progress=False)
    assert (again.written, again.skipped) == (0, len(scans)) and plan.jobs[0].semantic.stat().st_mtime_ns == stamp
    plan.jobs[-1].semantic.unlink()
    redo = predict_jobs(run.predictor, plan, ckpt, show_progress=False)
    assert (redo.written, redo.skipped) == (1, len(scans) - 1) and plan.jobs[-1].semantic.is_file()
    assert not list(out.rglob("*.tmp"))


def test_batch_prediction_nuscenes_root_is_a_lidarseg_submission(run, tiny_run, tmp_path):
    from m3net.data.datasets.formats.nuscenes import NUSCENES_SUBMISSION_META
    from m3net.engine.batch_predict import plan_inputs, predict_jobs

    root = _synthetic_root(run, "nuscenes")
    reader = run.setup.reader("nuscenes", "train")  # 3 scans: a batch of 2 and one of 1
    out = tmp_path / "nus"
    plan = plan_inputs("nuscenes", root, out, split="train")
    result = predict_jobs(run.predictor, plan, tiny_run / "checkpoints" / "last.pt", batch_size=2, num_workers=1,
                          show_progress=False)  # scans read in a background process
    tokens = [frame["channels"]["LIDAR_TOP"]["token"] for frame in reader.frames]
    assert sorted(p.name for p in (out / "lidarseg" / "train").iterdir()) == sorted(f"{t}_lidarseg.bin" for t in tokens)
    assert json.loads((out / "train" / "submission.json").read_text()) == {"meta": NUSCENES_SUBMISSION_META}
    assert result.written == len(tokens)
    for index, token in enumerate(tokens):
        ids = np.fromfile(out / "lidarseg" / "train" / f"{token}_lidarseg.bin", dtype=np.uint8)
        scan = reader[index]
        assert ids.shape[0] == scan.num_points and ids.min() >= 1 and ids.max() <= 16
        assert np.array_equal(ids.astype(np.int64) - 1, run.predictor.predict_scan(scan))  # batch of 2 == one by one


class _PanopticPredictor:
    """Wraps a Predictor, adds instance ids (a made-up rule: one instance per thing class present)."""

    panoptic = True

    def __init__(self, predictor, thing_mask, fail_after=None):
        self.inner, self.setup, self.thing = predictor, predictor.setup, np.asarray(thing_mask)
        self.calls, self.fail_after = 0, fail_after

    def predict_scans(self, scans):
        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise RuntimeError("simulated crash")
        out = []
        for semantic in self.inner.predict_scans(scans):
            instance = np.where(self.thing[semantic], semantic + 1, 0)
            out.append((semantic, instance))
        return out


def test_batch_prediction_panoptic_files_when_instances_are_predicted(run, tiny_run, tmp_path):
    from m3net.data.panoptic_format import decode_nuscenes_panoptic, decode_semantickitti_panoptic
    from m3net.engine.batch_predict import plan_inputs, predict_jobs

    ckpt = tiny_run / "checkpoints" / "last.pt"
    kitti = run.setup.reader("semantickitti", "val")
    plan = plan_inputs("semantickitti", _synthetic_root(run, "semantickitti"), tmp_path / "k", split="val")
    predictor = _PanopticPredictor(run.predictor, kitti.label_map.thing_mask)
    predict_jobs(predictor, plan, ckpt, show_progress=False)
    semantic, instance = decode_semantickitti_panoptic(np.fromfile(plan.jobs[0].semantic, dtype=np.uint32), kitti.label_map)
    expected = run.predictor.predict_scan(kitti[0])
    assert np.array_equal(semantic, expected)
    assert np.array_equal(instance, np.where(kitti.label_map.thing_mask[expected], expected + 1, 0))

    nus = run.setup.reader("nuscenes", "val")
    plan = plan_inputs("nuscenes", _synthetic_root(run, "nuscenes"), tmp_path / "n", split="val")
    predictor = _PanopticPredictor(run.predictor, nus.label_map.thing_mask)
    predict_jobs(predictor, plan, ckpt, show_progress=False)
    job = plan.jobs[0]
    assert job.panoptic == tmp_path / "n" / "panoptic" / "val" / f"{job.name}_panoptic.npz"
    with np.load(job.panoptic) as npz:
        semantic, instance = decode_nuscenes_panoptic(npz["data"], nus.label_map)
    expected = run.predictor.predict_scan(nus[0])
    assert np.array_equal(semantic, expected) and np.array_equal(instance > 0, nus.label_map.thing_mask[expected])


def test_batch_prediction_interrupted_run_leaves_complete_files_and_resumes(run, tiny_run, tmp_path):
    from m3net.engine.batch_predict import plan_inputs, predict_jobs

    ckpt = tiny_run / "checkpoints" / "last.pt"
    root = _synthetic_root(run, "waymo")
    plan = plan_inputs("waymo", root, tmp_path / "w", split="train")
    assert len(plan.jobs) >= 2
    with pytest.raises(RuntimeError, match="simulated crash"):
        predict_jobs(_PanopticPredictor(run.predictor, np.zeros(30, bool), fail_after=1), plan, ckpt, show_progress=False)
    done = [job for job in plan.jobs if job.semantic.is_file()]
    assert len(done) == 1 and not list((tmp_path / "w").rglob("*.tmp"))
    assert done[0].semantic.parent.parent == tmp_path / "w"  # <segment>/<frame>_segment.npy
    result = predict_jobs(run.predictor, plan, ckpt, show_progress=False)
    assert (result.written, result.skipped) == (len(plan.jobs) - 1, 1)
    values = np.load(plan.jobs[-1].semantic)
    assert values.dtype == np.int32 and values.min() >= 1 and values.max() <= 22


def test_batch_prediction_refuses_mixing_checkpoints_and_empty_folders(run, tiny_run, tmp_path):
    from m3net.data.scan import DataFormatError
    from m3net.engine.batch_predict import plan_inputs, predict_jobs

    scan = Path(run.setup.reader("semantickitti", "val")[0].source)
    out = tmp_path / "p"
    plan = plan_inputs("semantickitti", scan, out)
    predict_jobs(run.predictor, plan, tiny_run / "checkpoints" / "last.pt", show_progress=False)
    other = tmp_path / "other.pt"
    other.write_bytes((tiny_run / "checkpoints" / "last.pt").read_bytes() + b"x")
    for overwrite in (False, True):  # --overwrite redoes this checkpoint's files, it never mixes in another's
        with pytest.raises(DataFormatError, match=r"predictions of another checkpoint: .*last\.pt .*not .*other\.pt"):
            predict_jobs(run.predictor, plan, other, overwrite=overwrite, show_progress=False)
    assert json.loads((out / "m3net_predict.json").read_text())["checkpoint"].endswith("last.pt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataFormatError, match=r"empty.*no semantickitti scans found.*expected layout"):
        plan_inputs("semantickitti", tmp_path / "empty", out)
    with pytest.raises(FileNotFoundError, match="not found"):
        plan_inputs("semantickitti", tmp_path / "missing", out)


def _other_checkpoint(tiny_run: Path, path: Path) -> Path:
    """A loadable checkpoint with other contents (one more step recorded) than the tiny run's last.pt."""
    from m3net.engine.checkpoint import load_checkpoint, save_checkpoint

    state = load_checkpoint(tiny_run / "checkpoints" / "last.pt")
    state["trainer"]["global_step"] += 1
    return save_checkpoint(state, path)


def test_predict_cli_never_mixes_checkpoints_in_one_folder(run, tiny_run, tmp_path, capsys):
    """Single-scan mode rewrites its own scan, but a folder holding another checkpoint's predictions
    is refused (naming both checkpoints), and the folder's record is left as it was."""
    from m3net.cli.predict import main

    velodyne = Path(run.setup.reader("semantickitti", "train")[0].source).parent
    out = tmp_path / "sub"
    last = tiny_run / "checkpoints" / "last.pt"
    assert main([str(last), str(velodyne), "--dataset", "semantickitti", "--out", str(out), "--no-progress"]) == 0
    manifest = (out / "m3net_predict.json").read_text()
    labels = sorted(out.rglob("*.label"))
    stamps = [p.stat().st_mtime_ns for p in labels]
    other = _other_checkpoint(tiny_run, tmp_path / "other.pt")
    capsys.readouterr()
    for extra in ([], ["--overwrite"]):
        for target in (velodyne, sorted(velodyne.glob("*.bin"))[0]):  # folder mode and single-scan mode
            with pytest.raises(SystemExit) as exit_info:
                main([str(other), str(target), "--dataset", "semantickitti", "--out", str(out), "--no-progress", *extra])
            assert exit_info.value.code == 2
            err = capsys.readouterr().err
            assert "predictions of another checkpoint" in err and "last.pt" in err and "other.pt" in err, err
    assert (out / "m3net_predict.json").read_text() == manifest
    assert sorted(out.rglob("*.label")) == labels and [p.stat().st_mtime_ns for p in labels] == stamps
    # the same checkpoint may redo its own scan
    assert main([str(last), str(sorted(velodyne.glob("*.bin"))[0]), "--dataset", "semantickitti", "--out",
                 str(out), "--no-png", "--no-progress"]) == 0
    assert (out / "000000.label").is_file()


def test_failed_prediction_leaves_no_manifest(tiny_run, tmp_path, capsys):
    from m3net.cli.predict import main

    empty = tmp_path / "000000.bin"
    empty.write_bytes(b"")
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        main([str(tiny_run), str(empty), "--dataset", "semantickitti", "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "000000.bin" in err
    assert "warning" not in err  # the format error alone, not a synthetic-vs-real warning before it
    assert not (out / "m3net_predict.json").exists()


def test_predict_cli_folder_default_out_pictures_and_provenance(run, tiny_run, tmp_path, monkeypatch, capsys):
    from m3net.cli.predict import main
    from m3net.engine import open_checkpoint

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("M3NET_PROGRESS", "plain")
    provenance = open_checkpoint(tiny_run).state["provenance"]
    assert provenance["synthetic"] is True and set(provenance["datasets"]) == {"semantickitti", "nuscenes", "waymo"}
    velodyne = Path(run.setup.reader("semantickitti", "train")[0].source).parent
    assert main([str(tiny_run), str(velodyne), "--dataset", "semantickitti", "--png"]) == 0
    captured = capsys.readouterr()
    assert list(tmp_path.iterdir()) == []  # nothing in the current folder
    out = tiny_run / "predictions"
    try:
        sequence = velodyne.parent.name
        labels = sorted((out / "sequences" / sequence / "predictions").glob("*.label"))
        assert len(labels) == len(list(velodyne.glob("*.bin"))) == 3
        pictures = out / "pictures" / "sequences" / sequence
        assert sorted(p.name for p in pictures.glob("*_bev.png")) == sorted(f"{p.stem}_bev.png" for p in labels)
        # the labels beside the scans (sequences/XX/labels) give error maps and a score
        assert sorted(p.name for p in pictures.glob("*_bev_error.png")) == sorted(f"{p.stem}_bev_error.png" for p in labels)
        assert "score against the ground truth (3 labelled SYNTHETIC scans" in captured.out
        assert "predict semantickitti:" in captured.err and "\r" not in captured.err  # plain progress lines
        assert "SYNTHETIC" not in captured.err  # synthetic model on synthetic scans: no warning
        assert f"3 predicted, 0 already written" in captured.out
    finally:
        shutil.rmtree(out)
    # a dataset root + split: the reader's labels give error maps too
    root = _synthetic_root(run, "semantickitti")
    assert main([str(tiny_run), str(root), "--dataset", "semantickitti", "--split", "val", "--png",
                 "--out", str(tmp_path / "val")]) == 0
    assert "split val of the semantickitti root" in capsys.readouterr().out
    pictures = sorted(p.name for p in (tmp_path / "val" / "pictures" / "sequences" / "08").iterdir())
    labels = sorted((tmp_path / "val" / "sequences" / "08" / "predictions").glob("*.label"))
    assert len(labels) == 1 and f"{labels[0].stem}_bev_error.png" in pictures


def test_predict_cli_pictures_of_several_sequences_never_overwrite_each_other(run, tiny_run, tmp_path, capsys):
    """Sequences 11 and 12 of a test split hold the same frame numbers: 4 scans give 4 pictures."""
    from m3net.cli.predict import main

    source = sorted(Path(run.setup.reader("semantickitti", "train")[0].source).parent.glob("*.bin"))[:2]
    root = tmp_path / "kitti"
    for sequence in ("11", "12"):
        (root / "sequences" / sequence / "velodyne").mkdir(parents=True)
        for scan in source:
            shutil.copy(scan, root / "sequences" / sequence / "velodyne" / scan.name)
    out = tmp_path / "sub"
    assert main([str(tiny_run), str(root), "--dataset", "semantickitti", "--split", "test", "--png", "--out", str(out),
                 "--no-progress"]) == 0
    assert "4 predicted" in capsys.readouterr().out
    pictures = sorted(p.relative_to(out / "pictures").as_posix() for p in (out / "pictures").rglob("*_bev.png"))
    assert pictures == [f"sequences/{seq}/{scan.stem}_bev.png" for seq in ("11", "12") for scan in source]
    assert not list((out / "pictures").rglob("*_bev_error.png"))  # a test split has no labels


def test_folder_prediction_reads_the_labels_beside_the_scans(run, tmp_path):
    from m3net.data.scan import DataFormatError
    from m3net.engine.batch_predict import plan_inputs

    reader = run.setup.reader("semantickitti", "train")
    velodyne = Path(reader[0].source).parent
    plan = plan_inputs("semantickitti", velodyne.parent, tmp_path / "out")
    assert np.array_equal(plan.source[0].semantic, reader[0].semantic)  # the reader's own ground truth
    # a flat folder: NNNNNN.label beside NNNNNN.bin; a wrong label file is an error naming it
    flat = tmp_path / "flat"
    flat.mkdir()
    shutil.copy(reader[0].source, flat / "000000.bin")
    shutil.copy(velodyne.parent / "labels" / f"{Path(reader[0].source).stem}.label", flat / "000000.label")
    assert np.array_equal(plan_inputs("semantickitti", flat, tmp_path / "o2").source[0].semantic, reader[0].semantic)
    (flat / "000000.label").write_bytes(b"\0" * 8)
    with pytest.raises(DataFormatError, match=r"000000\.label.*2 labels"):
        plan_inputs("semantickitti", flat, tmp_path / "o3").source[0]
    waymo = run.setup.reader("waymo", "train")
    frame = Path(waymo.frames[0])
    waymo_plan = plan_inputs("waymo", frame.parent, tmp_path / "w")
    assert np.array_equal(waymo_plan.source[0].semantic, waymo[0].semantic)


def test_predict_cli_real_scan_warns_covers_far_points_and_draws_legend(tiny_run, tmp_path, capsys):
    from PIL import Image

    from m3net.cli.predict import main
    from m3net.engine import load_run

    box = np.asarray(load_run(tiny_run).setup.point_ranges["semantickitti"])
    scan_file = realdata_path("spvnas/assets/000000.bin")  # a real SemanticKITTI scan, ~80 m range
    labels_file = realdata_path("spvnas/assets/000000.label")
    points = np.fromfile(scan_file, dtype=np.float32).reshape(-1, 4)
    out = tmp_path / "one"
    assert main([str(tiny_run), str(scan_file), "--dataset", "semantickitti", "--out", str(out), "--labels",
                 str(labels_file), "--html", "--bev-extent", "20", "--bev-resolution", "0.5"]) == 0
    captured = capsys.readouterr()
    assert "trained on the SYNTHETIC benchmark and the input is not in a folder written by m3net-synth" in captured.err
    labels = np.fromfile(out / "000000.label", dtype=np.uint32)
    assert labels.shape[0] == points.shape[0]  # every point labelled, also the far ones
    outside = ~((points[:, :3] >= box[:3]) & (points[:, :3] <= box[3:])).all(axis=1)  # the tiny run's +-15 m box
    assert outside.mean() > 0.2
    assert f"note: {int(outside.sum())} of {len(points)} points" in captured.out
    with Image.open(out / "000000_bev.png") as image:
        assert image.width > 80 and image.height >= 80  # the 80 x 80 raster plus a legend
    assert (out / "000000_bev_error.png").is_file() and (out / "000000_view.html").stat().st_size > 1000


# ------------------------------------------------------------------------------ training, eval
def test_training_log_lines_with_eta_when_not_a_terminal(tiny_overrides, tmp_path, capsys, monkeypatch):
    from m3net.config import load_config
    from m3net.engine import Trainer

    monkeypatch.delenv("M3NET_PROGRESS", raising=False)  # pytest's captured streams are not TTYs
    cfg = load_config("quickstart", tiny_overrides + ["model.backbone.name=point_mlp", "model.backbone.channels=[8, 8]",
                                                     "experiment.progress_bar=true", "train.log_interval=1",
                                                     "train.iters_per_epoch=3", f"experiment.output_dir={tmp_path}"])
    Trainer(cfg).train()
    captured = capsys.readouterr()
    assert "\r" not in captured.err and "\r" not in captured.out
    steps = [line for line in captured.out.splitlines() if line.startswith("epoch 1 iter")]
    assert [line.split()[3] for line in steps] == ["1/3", "2/3", "3/3"]
    assert all(", ETA " in line for line in steps)
    assert "eval semantickitti:" in captured.err  # validation progress, plain


def test_training_bar_on_a_terminal_shows_the_overall_eta(tiny_overrides, tmp_path, capsys, monkeypatch):
    from m3net.config import load_config
    from m3net.engine import Trainer

    monkeypatch.setenv("M3NET_PROGRESS", "bar")  # as on a terminal
    cfg = load_config("quickstart", tiny_overrides + ["model.backbone.name=point_mlp", "model.backbone.channels=[8, 8]",
                                                     "experiment.progress_bar=true", "train.log_interval=1",
                                                     "train.epochs=2", f"experiment.output_dir={tmp_path}"])
    trainer = Trainer(cfg)
    trainer.train()
    captured = capsys.readouterr()
    assert "epoch 2/2" in captured.err and "total_eta=" in captured.err
    assert "epoch 1 iter" not in captured.out  # the bar replaces the log lines on screen ...
    assert "epoch 2 iter 2/2 step 4/4" in (trainer.run_dir / "train.log").read_text()  # ... not in the log file


def test_eval_cli_writes_confusion_matrices_into_the_run_folder(tiny_run, tmp_path, capsys, monkeypatch):
    from m3net.cli.evaluate import main

    monkeypatch.setenv("M3NET_PROGRESS", "plain")
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run, ignore=shutil.ignore_patterns("predictions"))
    assert main([str(run), "--tta", "eval.tta.scales=[1.0]", "eval.tta.flips=[none, x]"]) == 0
    captured = capsys.readouterr()
    assert "eval nuscenes (2 TTA views): 1/1 batches (100%)" in captured.err
    folder = run / "eval" / "best-tta" if (run / "checkpoints" / "best.pt").exists() else run / "eval" / "last-tta"
    for name in ("semantickitti", "nuscenes", "waymo"):
        record = json.loads((folder / f"confusion_{name}.json").read_text())
        assert record["num_points"] > 0 and (folder / f"confusion_{name}.png").read_bytes()[:4] == b"\x89PNG"


def test_ctrl_c_stops_cleanly_writes_a_checkpoint_and_says_how_to_resume(tiny_overrides, tmp_path):
    from m3net.engine import load_checkpoint

    run_dir = tmp_path / "run"
    args = [sys.executable, "-m", "m3net.cli.train", "--run-dir", str(run_dir), *tiny_overrides,
            "model.backbone.name=point_mlp", "model.backbone.channels=[8, 8]", "train.iters_per_epoch=100000",
            "train.log_interval=1", "experiment.num_threads=1"]
    env = {**os.environ, "M3NET_PROGRESS": "plain", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 120
        for line in proc.stdout:
            if line.startswith("epoch 1 iter 2/"):
                break
            assert time.monotonic() < deadline, "training did not start"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert f"resume with: m3net-train --resume {run_dir}" in err
    state = load_checkpoint(run_dir / "checkpoints" / "last.pt")  # verifies the checksum
    step = state["trainer"]["global_step"]
    assert step >= 2 and state["trainer"]["iter_in_epoch"] == step and state["trainer"]["epoch"] == 0
    assert f"checkpoint written at step {step}" in err
    assert not (run_dir / "run.lock").exists()  # the folder was released


# ------------------------------------------------------------------------------------- warnings
def test_no_runtime_or_jit_deprecation_warnings():
    """The ray caster's inf * 0 RuntimeWarning and torch's `torch.jit.script_method` deprecation
    warnings are gone: synthetic frames (every layout) and the package imports run with them as errors."""
    import warnings

    from m3net.data.synthetic import LAYOUTS, synthesize_frame

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for seed, (layout, dataset) in enumerate(zip(LAYOUTS, ("nuscenes", "semantickitti", "waymo"))):
            frame = synthesize_frame(dataset, np.random.default_rng(seed), layout=layout, with_images=False)
            assert len(frame.sweep.points) > 0
    code = ("import m3net, m3net.engine, m3net.models, m3net.viz, m3net.data.synthetic, m3net.cli.train\n"
            "from torch.utils.tensorboard import SummaryWriter\n")
    result = subprocess.run([sys.executable, "-W", "error::DeprecationWarning", "-W", "error::RuntimeWarning",
                             "-W", "error::FutureWarning", "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]


def test_ctrl_c_waits_for_the_step_and_a_second_one_breaks_in():
    from m3net.engine.trainer import _StopRequest

    stop = _StopRequest()
    with pytest.raises(KeyboardInterrupt):
        with stop.deferred():
            stop._handler(signal.SIGINT, None)  # first Ctrl-C inside a step: the step goes on ...
            finished = True
    assert finished and stop.requested and not stop.mid_step  # ... and the interrupt comes after it
    stop = _StopRequest()
    with pytest.raises(KeyboardInterrupt):
        with stop.deferred():
            stop._handler(signal.SIGINT, None)
            stop._handler(signal.SIGINT, None)  # second one: at once, and the step is marked unfinished
    assert stop.mid_step
    stop = _StopRequest()
    with pytest.raises(KeyboardInterrupt):
        stop._handler(signal.SIGINT, None)  # outside a step (loading data, evaluating): at once
    assert not stop.mid_step
    stop.ignore = True
    stop._handler(signal.SIGINT, None)  # while the checkpoint is written: ignored


# ------------------------------------------------------------------------------ reproducibility
def test_run_records_commit_command_host_and_resolved_config(tiny_run):
    import socket

    import yaml

    from m3net.cli.synth import synthetic_folder
    from m3net.config import config_from_dict
    from m3net.engine import open_checkpoint

    text = (tiny_run / "config.yaml").read_text()
    header = [line[2:] for line in text.splitlines() if line.startswith("# ")]
    info = dict(line.split(": ", 1) for line in header[1:])
    assert info["host"] == socket.gethostname() and "pytest" in info["command"]
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0 and (REPO / "python" / "m3net").resolve() == Path(__import__("m3net").__file__).parent:
        assert info["git_commit"].split("+")[0] == head.stdout.strip()
    cfg = config_from_dict(yaml.safe_load(text))  # the comments leave a config the loader reads
    assert synthetic_folder(str(tiny_run)) == Path(open_checkpoint(tiny_run).state["provenance"]["datasets"]
                                                   ["semantickitti"]["root"]).parent
    log = (tiny_run / "train.log").read_text()
    assert f"host: {socket.gethostname()}" in log and "run info: " in log
    assert "resolved config:\n" in log and yaml.safe_dump(cfg.to_dict()["train"], sort_keys=False).splitlines()[0] in log
    state = open_checkpoint(tiny_run).state
    assert state["run_info"]["host"] == socket.gethostname() and state["run_info"]["command"] == info["command"]


def test_thread_count_is_the_free_cores(monkeypatch):
    from m3net.engine import run_info

    monkeypatch.setattr(run_info.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    for load, threads in ((0.1, 2), (0.9, 1), (6.0, 1)):
        monkeypatch.setattr(run_info.os, "getloadavg", lambda load=load: (load, load, load))
        assert run_info.choose_num_threads()[0] == threads


# ---------------------------------------------------------------------------------- small things
def test_unknown_preset_suggests_the_closest_and_a_runs_folder_lists_its_runs(tiny_run, tmp_path, capsys):
    from m3net.config import ConfigError, load_config
    from m3net.engine.checkpoint import find_checkpoint

    with pytest.raises(ConfigError, match="unknown config preset 'quikstart'; did you mean 'quickstart'"):
        load_config("quikstart")
    runs = tmp_path / "runs"
    (runs / "a" / "checkpoints").mkdir(parents=True)
    (runs / "a" / "checkpoints" / "last.pt").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match=r"it holds the runs a: name one, e\.g\. .*runs/a"):
        find_checkpoint(runs)


def test_help_texts_read_as_plain_text(capsys):
    from m3net.cli import cache_features, predict, viz

    assert "one scan, a folder of scans or a dataset split" in predict.build_parser().format_help()
    assert viz.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: m3net-viz") and "``" not in text
    with pytest.raises(SystemExit):
        cache_features.main(["--help"])
    assert "``" not in capsys.readouterr().out
