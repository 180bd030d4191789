"""The committed flow Cerebellum on one held-out Ordered episode through the whole stack, with the oracle Brain and
the oracle Critic so that System One is what is measured (``trisystem cerebellum eval``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cerebellum.flow.backend import committed_checkpoint
from trisystem import cli

pytestmark = pytest.mark.slow


def test_one_held_out_ordered_episode_with_flow(tmp_path: Path) -> None:
    checkpoint = committed_checkpoint()
    assert checkpoint is not None, "no flow checkpoint committed under models/cerebellum"
    out = tmp_path / "eval.json"
    assert cli.main(["cerebellum", "eval", "--checkpoint", str(checkpoint), "--option", "noise_scale=0",
                     "--scenario", "ordered", "--episodes", "1", "--seed-start", "2100", "--time-limit", "90",
                     "--json", str(out), "--quiet"]) == 0
    ep = json.loads(out.read_text())["episodes"][0]
    summary = json.loads((Path(ep["run_dir"]) / "summary.json").read_text())
    # the policy drove the robot for the whole episode: chunks flowed, no server failed, the twin scored it
    assert summary["chunks_sent"] > 10 and not summary["degraded"], summary
    assert ep["state"] in ("succeeded", "timeout") and ep["attempted"], ep
    if checkpoint.name == "flow":  # the checkpoint the stack runs by default meets the Ordered goal
        assert ep["success"], ep
