"""``soak_figures``: growth from the baseline episode to the last, by point, by cycle means and by fitted line,
restarts; the rows kept out of the printed figures."""

from __future__ import annotations

import json

from trisystem.evaluation.soak import soak_figures
from trisystem.evaluation.up_process import emit_figures


def _rows(rss: list[int], pids: list[int] | None = None, files: int = 10) -> list[dict]:
    pids = pids or [1] * len(rss)
    return [{"episode": i + 1, "state": "succeeded", "twin_success": True,
             "processes": {"critic": {"pid": pid, "rss_kib": r, "anon_kib": r * 9 // 10, "open_files": files,
                                      "threads": 4, "cpu_s": 1.0}}}
            for i, (r, pid) in enumerate(zip(rss, pids, strict=True))]


def test_a_steady_leak_is_over_the_limit_and_a_flat_process_is_not() -> None:
    leaking = soak_figures(_rows([1000 + 20 * i for i in range(10)]), baseline=2)
    rss = leaking["processes"]["critic"]["rss_kib"]
    assert rss["first"] == 1020 and rss["last"] == 1180
    assert rss["growth_pct"] == round(100 * 160 / 1020, 2) and abs(rss["trend_growth_pct"] - rss["growth_pct"]) < 0.5
    assert leaking["over_limit"] == ["critic rss_kib", "critic anon_kib"]
    flat = soak_figures(_rows([1000] * 10), baseline=2)
    assert flat["over_limit"] == [] and flat["processes"]["critic"]["open_files"]["growth_pct"] == 0.0


def test_one_high_last_sample_alone_is_no_leak() -> None:
    figures = soak_figures(_rows([1000] * 9 + [1100]), baseline=1)
    rss = figures["processes"]["critic"]["rss_kib"]
    assert rss["growth_pct"] == 10.0 and rss["trend_growth_pct"] < 5.0
    assert figures["over_limit"] == []


def test_a_restarted_process_counts_from_its_restart() -> None:
    figures = soak_figures(_rows([5000, 5000, 900, 1000, 1000, 1000], pids=[1, 1, 2, 2, 2, 2]), baseline=2)
    critic = figures["processes"]["critic"]
    assert critic["restarts"] == 1 and critic["pid"] == 2 and critic["from_episode"] == 3
    assert critic["rss_kib"]["first"] == 900


def test_a_scenario_cycle_is_no_growth_but_a_leak_under_it_is() -> None:
    cycle = [1000, 1100, 950, 1000]  # one episode of each scenario: the level each leaves behind
    rows = _rows(cycle * 12 + cycle[:2])  # 50 episodes: the baseline (5) and the last (50) differ in scenario
    figures = soak_figures(rows, baseline=5)
    rss = figures["processes"]["critic"]["rss_kib"]
    assert rss["growth_pct"] == 10.0 and abs(rss["cycle_growth_pct"]) < 3 and abs(rss["trend_growth_pct"]) < 3
    assert figures["over_limit"] == []
    leaking = soak_figures(_rows([r + 3 * i for i, r in enumerate(cycle * 12 + cycle[:2])]), baseline=5)
    assert leaking["processes"]["critic"]["rss_kib"]["cycle_growth_pct"] > 5
    assert "critic rss_kib" in leaking["over_limit"]


def test_the_rows_go_to_the_file_but_not_to_the_screen(tmp_path, capsys) -> None:  # noqa: ANN001
    figures = {"episodes": 2, "rows": [{"episode": 1}, {"episode": 2}]}
    emit_figures(figures, tmp_path / "soak.json", not_printed=("rows",))
    assert json.loads(capsys.readouterr().out) == {"episodes": 2}
    assert json.loads((tmp_path / "soak.json").read_text()) == figures
