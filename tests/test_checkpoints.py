"""Checkpoint safety: plain data loaded with weights_only=True, a checksum of the payload, clear
errors for malicious and damaged files, and resuming past a damaged last.pt."""
from __future__ import annotations

import builtins
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from m3net.engine import CheckpointError, load_checkpoint, open_checkpoint, save_checkpoint
from m3net.engine.checkpoint import CHECKSUM_KEY, capture_rng_state, restore_rng_state


def _main(command: str):
    from m3net.cli.evaluate import main as eval_main
    from m3net.cli.predict import main as predict_main
    from m3net.cli.train import main as train_main

    return {"m3net-train": train_main, "m3net-eval": eval_main, "m3net-predict": predict_main}[command]


def _fails_with_one_line(command: str, argv: list[str], capsys) -> str:
    """Run an m3net command that must fail: exit code 2 and exactly one `<prog>: error:` line."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        _main(command)(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{command}: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


def _run_with(tmp_path: Path, tiny_run: Path, name: str, data: bytes | None = None) -> Path:
    """A copy of the shared run whose checkpoints/ holds only ``name`` (with ``data`` if given)."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    for path in (run / "checkpoints").iterdir():
        if path.name != "last.pt":
            path.unlink()
    source = run / "checkpoints" / "last.pt"
    target = run / "checkpoints" / name
    if data is not None:
        source.unlink()
        target.write_bytes(data)
    elif source != target:
        source.rename(target)
    return run


# ------------------------------------------------------------------------------------ plain data
def test_checkpoints_hold_plain_data_and_a_checksum(tiny_run, tmp_path):
    state = torch.load(tiny_run / "checkpoints" / "last.pt", weights_only=True)  # no custom globals needed
    assert state[CHECKSUM_KEY].startswith("sha256:") and isinstance(state["rng"]["numpy"]["key"], list)
    assert load_checkpoint(tiny_run / "checkpoints" / "last.pt")["trainer"]["global_step"] == 2
    with pytest.raises(TypeError, match=r"state\['meta'\]\['scale'\] is a numpy.float64"):
        save_checkpoint({"meta": {"scale": np.float64(1.0)}}, tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def test_interrupted_writes_leave_the_previous_file(tmp_path):
    from m3net._io import atomic_write

    target = save_checkpoint({"step": 1}, tmp_path / "last.pt")

    def dies_half_way(handle):
        handle.write(b"half a checkpoint")
        raise KeyboardInterrupt  # a crash / kill mid-write

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, dies_half_way)
    assert load_checkpoint(target)["step"] == 1 and [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_rng_state_round_trips_as_plain_data():
    state = capture_rng_state()
    expected = (np.random.random(3), torch.rand(3), __import__("random").random())
    restore_rng_state(state)
    assert np.array_equal(np.random.random(3), expected[0]) and torch.equal(torch.rand(3), expected[1])
    assert __import__("random").random() == expected[2]


# ----------------------------------------------------------------------------------- malicious
class _WritesMarker:
    """Unpickling this object runs code: it writes a marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return builtins.exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",)


def test_malicious_checkpoint_never_runs_code(tiny_run, tmp_path, capsys):
    marker = tmp_path / "marker"
    state = load_checkpoint(tiny_run / "checkpoints" / "last.pt")
    evil = tmp_path / "evil.pt"
    torch.save({**state, "extra": _WritesMarker(marker), CHECKSUM_KEY: "sha256:0"}, evil)
    torch.load(evil, weights_only=False)  # the file is armed: a plain unpickle runs its code
    assert marker.read_text() == "pwned"
    marker.unlink()

    scan = Path(open_checkpoint(tiny_run).state["config"]["data"]["synthetic"]["root"])  # any existing path
    err = _fails_with_one_line("m3net-predict", [str(evil), str(scan), "--dataset", "semantickitti"], capsys)
    assert "evil.pt: refusing to load: its pickle asks for 'exec'" in err
    run = _run_with(tmp_path, tiny_run, "best.pt", evil.read_bytes())
    assert "refusing to load" in _fails_with_one_line("m3net-eval", [str(run)], capsys)
    run = _run_with(tmp_path / "t", tiny_run, "last.pt", evil.read_bytes())
    assert "refusing to load" in _fails_with_one_line("m3net-train", ["--resume", str(run)], capsys)
    assert not marker.exists()


# ------------------------------------------------------------------------------------- damaged
def _overwrite_4k_inside_a_tensor(data: bytes) -> bytes:
    """4 KB of other bytes inside the largest tensor record: the zip stays valid, torch.load succeeds."""
    import io

    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        info = max((i for i in archive.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
        header = data[info.header_offset : info.header_offset + 30]
        start = info.header_offset + 30 + int.from_bytes(header[26:28], "little") + int.from_bytes(header[28:30], "little")
    assert info.file_size >= 4096
    damaged = bytearray(data)
    damaged[start : start + 4096] = bytes((b + 1) % 256 for b in damaged[start : start + 4096])
    return bytes(damaged)


def _damaged(kind: str, good: bytes) -> bytes:
    return {
        "truncated": good[: len(good) // 2],
        "zero-byte": b"",
        "garbage": np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8).tobytes(),
        "4KB-overwritten": _overwrite_4k_inside_a_tensor(good),
    }[kind]


@pytest.mark.parametrize("kind", ["truncated", "zero-byte", "garbage", "4KB-overwritten"])
def test_damaged_checkpoint_is_one_clear_error(kind, tiny_run, tmp_path, capsys):
    good = (tiny_run / "checkpoints" / "last.pt").read_bytes()
    data = _damaged(kind, good)
    if kind == "4KB-overwritten":  # the silent case: torch itself accepts the file
        (tmp_path / "probe.pt").write_bytes(data)
        torch.load(tmp_path / "probe.pt", weights_only=True)
    run = _run_with(tmp_path, tiny_run, "last.pt", data)
    err = _fails_with_one_line("m3net-train", ["--resume", str(run)], capsys)
    assert "last.pt: " in err
    expected = {"truncated": "truncated, corrupted", "zero-byte": "empty (0 bytes)", "garbage": "truncated, corrupted",
                "4KB-overwritten": "checksum mismatch"}[kind]
    assert expected in err
    assert expected in _fails_with_one_line("m3net-eval", [str(run / "checkpoints" / "last.pt")], capsys)


def test_damaged_last_pt_falls_back_to_the_newest_good_checkpoint(tiny_run, tmp_path, capsys):
    from m3net.cli.train import main as train_main

    run = shutil.copytree(tiny_run, tmp_path / "run")
    last = run / "checkpoints" / "last.pt"
    last.write_bytes(_overwrite_4k_inside_a_tensor(last.read_bytes()))
    warnings = []
    loaded = open_checkpoint(run, prefer=("last.pt",), fallback=True, warn=warnings.append)
    assert loaded.path.name in ("epoch_0001.pt", "best.pt") and loaded.state["trainer"]["global_step"] == 2
    assert len(warnings) == 1 and "last.pt: checksum mismatch" in warnings[0] and f"Resuming from {loaded.path}" in warnings[0]
    capsys.readouterr()
    assert train_main(["--resume", str(run)]) == 0
    err = capsys.readouterr().err
    assert "m3net-train: warning: " in err and "checksum mismatch" in err and "Resuming from" in err
    for other in (run / "checkpoints").glob("*.pt"):  # every checkpoint damaged: one error naming each
        if other.name != "last.pt":
            other.write_bytes(b"")
    with pytest.raises(CheckpointError, match="no usable checkpoint: .*checksum mismatch.*empty"):
        open_checkpoint(run, prefer=("last.pt",), fallback=True)
