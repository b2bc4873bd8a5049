"""Shared fixtures. Real-data checks need ../shared and are marked ``shared``; they skip cleanly
(with a message) when it is absent."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.exists():
        pytest.skip(f"{SHARED} not available (real-data check)")
    return SHARED


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(2)
    yield


def textured_image(height: int, width: int, seed: int = 0, color: bool = False) -> np.ndarray:
    """Smooth multi-scale random texture (uint8) for matcher smoke tests."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3 if color else 1), np.float32)
    for scale in (4, 8, 16, 32):
        small = rng.random((max(2, height // scale), max(2, width // scale), img.shape[2]))
        up = cv2.resize(small.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
        img += up.reshape(img.shape) * scale
    img = (img - img.min()) / (img.max() - img.min()) * 255
    img = img.astype(np.uint8)
    return img if color else img[:, :, 0]


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true", default=False,
                     help="also run tests marked slow (CI does when ../shared exists)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--slow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
