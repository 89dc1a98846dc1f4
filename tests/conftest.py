"""Shared test fixtures: devices to run on and the location of the real-data fixtures."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

SHARED = Path(__file__).resolve().parents[2] / "shared"
REALDATA = SHARED / "realdata"

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
DEVICES = ["cpu", pytest.param("cuda", marks=CUDA)]


def realdata_path(relative: str) -> Path:
    path = REALDATA / relative
    if not path.exists():
        pytest.skip(f"real-data fixture {path} not present (expected ../shared beside the checkout)")
    return path


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    return request.param
