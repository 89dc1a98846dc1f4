"""Importing m3net refuses an extension built against another torch, naming both versions."""
import pytest
import torch

import m3net
from m3net import _loading


def test_version_mismatch_names_both_versions_and_the_fix(monkeypatch):
    monkeypatch.setattr(m3net.build_info, "TORCH_VERSION", "1.0.0+elsewhere")
    with pytest.raises(ImportError) as excinfo:
        _loading.load_extension()
    message = str(excinfo.value)
    assert "1.0.0+elsewhere" in message and torch.__version__ in message
    assert "--no-build-isolation" in message


def test_matching_build_loads():
    module, info = _loading.load_extension()
    assert info.TORCH_VERSION == torch.__version__
    assert hasattr(torch.ops.m3net, "voxelize")
