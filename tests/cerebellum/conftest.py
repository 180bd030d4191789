"""A flow policy trained a few steps on a small twin recording (real trainer, real checkpoint)."""

from __future__ import annotations

from pathlib import Path

import pytest

from trisystem import cli


@pytest.fixture(scope="session")
def demonstrations(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three Ordered episodes (seeds 2-4, faults 0.5) long enough for the large bowl to be placed, then cut in the
    small bowl's attempt (recorded as timed out). Seed 2's large bowl is dropped (an accident, then a retry cut by
    the end): a trainer keeps seeds 3 and 4's large bowl only, and the split at 0.34 validates on seed 4. About 20 s
    to record."""
    out = tmp_path_factory.mktemp("demonstrations") / "ds"
    assert cli.main(["twin", "collect", "--scenario", "ordered", "--seed-start", "2", "--episodes", "3",
                     "--max-steps", "170", "--faults", "0.5", "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="session")
def checkpoint(demonstrations: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("flow_ckpt") / "flow"
    assert cli.main(["cerebellum", "train", "--data", str(demonstrations), "--out", str(out), "--source", "gt",
                     "--epochs", "1", "--batch-size", "16", "--frame-stride", "3", "--horizon", "10",
                     "--val-fraction", "0.34", "--threads", "1", "--quiet",
                     "--shift", "2", "--ema", "0.9", "--pose-loss", "0.5", "--pose-condition"]) == 0
    return out
