"""Run folders: unique names claimed atomically, one live run per folder, stale locks taken over."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from m3net.engine.run_dir import LOCK_FILE, RunDirError, RunDirLock, RunDirLockedError, create_run_dir

_HOLD = """
import sys, time
from m3net.engine.run_dir import RunDirLock
lock = RunDirLock(sys.argv[1]); lock.acquire(log=lambda m: None)
print("locked", flush=True)
time.sleep(120)
"""


def _hold_lock(run_dir: Path) -> subprocess.Popen:
    """Another process holding the run folder's lock (it prints 'locked' once it has it)."""
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_run_dir_names_are_claimed_atomically(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    first = create_run_dir(runs, "quickstart", "20260101-000000")
    assert first.name == "quickstart-20260101-000000"
    assert create_run_dir(runs, "quickstart", "20260101-000000").name == "quickstart-20260101-000000-1"
    # The race: another run creates the folder between our look and our mkdir. The one
    # that loses must move on to the next name, never share the winner's folder.
    real_mkdir = Path.mkdir
    competitor: list[Path] = []

    def mkdir_after_a_competitor(self, *args, **kwargs):
        if self.parent == runs and not competitor:
            real_mkdir(self)  # the other run wins this name just before us
            competitor.append(self)
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir_after_a_competitor)
    ours = create_run_dir(runs, "quickstart", "20260101-000001")
    assert competitor == [runs / "quickstart-20260101-000001"] and ours == runs / "quickstart-20260101-000001-1"


def test_a_locked_run_dir_is_refused_and_a_stale_lock_taken_over(tmp_path):
    holder = _hold_lock(tmp_path)
    try:
        with pytest.raises(RunDirLockedError, match=rf"in use by another m3net run, PID {holder.pid} on "):
            RunDirLock(tmp_path).acquire()
    finally:
        holder.send_signal(signal.SIGKILL)  # dies without cleaning up: its lock file stays behind
        holder.wait()
    assert (tmp_path / LOCK_FILE).is_file()
    messages: list[str] = []
    lock = RunDirLock(tmp_path)
    lock.acquire(log=messages.append)
    assert len(messages) == 1 and f"taking over the stale lock of PID {holder.pid}" in messages[0]
    assert f'"pid": {os.getpid()}' in (tmp_path / LOCK_FILE).read_text()
    lock.release()
    assert not (tmp_path / LOCK_FILE).exists()
    with RunDirLock(tmp_path):  # a released lock is simply free again, no message
        pass


def test_two_runs_in_one_run_dir(tiny_overrides, tmp_path):
    run_dir = tmp_path / "shared-run"
    cmd = [sys.executable, "-m", "m3net.cli.train", "--run-dir", str(run_dir), *tiny_overrides,
           "model.backbone.name=point_mlp", "model.backbone.channels=[16, 16]", "train.iters_per_epoch=6"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    runs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    results = [(run.wait(timeout=300), run.stderr.read()) for run in runs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    refused = next(err for code, err in results if code == 2).strip().splitlines()
    # the loser either met the winner's lock or (if it came late) the winner's checkpoints
    assert len(refused) == 1 and refused[0].startswith("m3net-train: error: run folder ")
    assert "in use by another m3net run" in refused[0] or "already holds the checkpoints" in refused[0]
    log = (run_dir / "train.log").read_text()
    assert log.count("run folder ") == 1 and log.count("validation after epoch") == 1  # one run's log only
    assert not (run_dir / LOCK_FILE).exists()


def test_trainer_refuses_a_folder_in_use_or_holding_another_run(tiny_overrides, tiny_run, tmp_path):
    from m3net.config import load_config
    from m3net.engine import Trainer

    cfg = load_config("quickstart", tiny_overrides + ["model.backbone.name=point_mlp", "model.backbone.channels=[16, 16]"])
    busy = tmp_path / "busy"
    busy.mkdir()
    holder = _hold_lock(busy)
    try:
        with pytest.raises(RunDirLockedError, match=f"PID {holder.pid}"):
            Trainer(cfg, run_dir=busy)
    finally:
        holder.kill()
        holder.wait()
    finished = shutil.copytree(tiny_run, tmp_path / "finished")
    with pytest.raises(RunDirError, match="already holds the checkpoints of another run: continue it with --resume"):
        Trainer(cfg, run_dir=finished)
    resumed = Trainer(cfg, resume=finished / "checkpoints" / "last.pt")  # the way to continue it
    assert (finished / LOCK_FILE).is_file()
    resumed.close()
    assert not (finished / LOCK_FILE).exists()


@pytest.mark.parametrize("layout", ["empty root", "layout without scans", "empty nuscenes root"])
def test_a_dataset_root_without_scans_is_one_error_and_no_run_folder(layout, tiny_overrides, tmp_path, capsys):
    from m3net.cli.train import main as train_main

    name = "nuscenes" if "nuscenes" in layout else "semantickitti"
    root = tmp_path / "dataset"
    root.mkdir()
    if layout == "layout without scans":
        for sub in ("velodyne", "labels"):
            (root / "sequences" / "00" / sub).mkdir(parents=True)
    runs = tmp_path / "runs"
    with pytest.raises(SystemExit) as exit_info:
        train_main([*tiny_overrides, f"data.datasets=[{name}]", f"data.roots.{name}={root}", f"experiment.output_dir={runs}"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("m3net-train: error: ") and "\n" not in err and "Traceback" not in err
    assert f"dataset '{name}'" in err and str(root) in err and "expected layout: " in err
    assert ("samples/LIDAR_TOP" if name == "nuscenes" else "sequences/<XX>/velodyne/*.bin") in err
    assert not runs.exists() or not any(runs.iterdir())  # no stray run folder
