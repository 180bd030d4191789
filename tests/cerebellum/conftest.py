"""A flow policy trained a few steps on the small twin recording (real trainer, real checkpoint)."""

from __future__ import annotations

from pathlib import Path

import pytest

from trisystem import cli


@pytest.fixture(scope="session")
def checkpoint(recorded: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("flow_ckpt") / "flow"
    assert cli.main(["cerebellum", "train", "--data", str(recorded), "--out", str(out), "--source", "gt",
                     "--epochs", "1", "--batch-size", "16", "--frame-stride", "3", "--horizon", "10",
                     "--val-fraction", "0.34", "--threads", "1", "--quiet",
                     "--shift", "2", "--ema", "0.9", "--pose-loss", "0.5"]) == 0
    return out
