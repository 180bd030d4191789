"""The outputs of ``eval table1`` / ``table2``: the JSON document, a markdown table with the paper's numbers beside
ours, and a bar plot with Wilson 95 % intervals."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from trisystem.jsonable import json_safe

LABELS = {"single": "Single", "dual": "Dual", "tri": "Tri", "ordered": "Ordered", "scattered": "Scattered",
          "left_cup": "Left cup", "fallen": "Fallen"}


def _label(key: str, doc: dict[str, Any] | None = None) -> str:
    return (doc or {}).get("labels", {}).get(key) or LABELS.get(key, key)


def _num(value: Any, digits: int = 1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _ours(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "–"
    lo, hi = cell["success_ci95"]
    return f"{cell['successes']}/{cell['episodes']} ({100 * cell['success_rate']:.0f} %, {100 * lo:.0f}–{100 * hi:.0f})"


def _setting(doc: dict[str, Any]) -> str:
    clock = ("the simulated clock (Brain and Cerebellum answers charged "
             f"{'nothing' if doc['charge'] == 'zero' else 'their measured model time'}, the Critic on every "
             f"{'' if doc['critic_every'] == 1 else str(doc['critic_every']) + '-th '}tick)"
             if doc["clock"] == "sim" else "the wall clock")
    return (f"{doc['trials']} trials per cell on held-out seeds {doc['seeds'][0]}–{doc['seeds'][-1]}, {clock}; an "
            f"episode ends at the system's claim of completion, {doc['end_after_success_s']:g} s after the twin shows "
            f"the task done, or at {doc['time_limit_s']:g} s. Success is the twin's: a claim the twin does not back "
            f"is a false completion. Wall time: {doc['evaluation_wall_s'] / 60:.1f} min for this run, "
            f"{doc['episodes_wall_s'] / 60:.1f} min of episodes in all (resumed ones included).")


def markdown(doc: dict[str, Any]) -> str:
    """Ours beside the paper's per row and column, then the per-episode figures of every cell."""
    rows, cols = list(doc["cells"]), list(dict.fromkeys(sc for row in doc["cells"].values() for sc in row))
    paper = doc["paper"]
    lines = [f"# {doc['title']} on the twin ({doc['backends_kind']} backends)", "", _setting(doc), "",
             "| | " + " | ".join(_label(c) for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for row in rows:
        ours = " | ".join(_ours(doc["cells"][row].get(c)) for c in cols)
        lines.append(f"| {_label(row, doc)} (ours) | {ours} |")
        theirs = paper["successes"].get(row, {})
        lines.append(f"| {_label(row, doc)} (paper) | " + " | ".join(
            f"{theirs[c]}/{paper['trials']}" if c in theirs else "–" for c in cols) + " |")
    lines += ["", "Per episode, mean over the cell (anomaly to flush: median ticks from the first frame showing the "
              "push to the `<aci>` flush; oscillations: subtask switches no completion or accident explains; idle "
              "plans: answers naming a goal already met or a cup that stands; hold: seconds with an empty buffer):", "",
              "| | scenario | Brain calls | by reason | ≤ 1.5× minimum | sim time (s) | anomaly→flush | stagnation "
              "resets | oscillations | idle plans | hold (s) | false completions | ended |", "|---" * 13 + "|"]
    for row in rows:
        for c in cols:
            cell = doc["cells"][row].get(c)
            if cell is None:
                continue
            reasons = ", ".join(f"{r} {v:.1f}" for r, v in cell.get("brain_calls_by_reason", {}).items())
            ended = ", ".join(f"{k} {v}" for k, v in sorted(cell.get("ended", {}).items()))
            figures = [f"{cell['brain_calls_per_episode']:.1f}", reasons or "–",
                       f"{cell.get('brain_calls_within_1.5x_minimum', '–')}/{cell['episodes']}",
                       _num(cell.get("sim_time_s_mean")), _num(cell.get("flush_after_push_ticks_median"), 0),
                       _num(cell.get("stagnation_resets_per_episode"), 2),
                       _num(cell.get("oscillations_per_episode"), 2), _num(cell.get("idle_plans_per_episode"), 2),
                       _num(cell.get("held_empty_s_per_episode")),
                       str(cell.get("false_completions", "–")), ended]
            lines.append(f"| {_label(row, doc)} | {_label(c)} | " + " | ".join(figures) + " |")
    lines += ["", "Backends:", ""]
    lines += [f"- {_label(row, doc)} ({m['mode']}): " + ", ".join(f"{k} `{v}`" for k, v in m["backends"].items())
              + "".join(f"; {k} options `{' '.join(o)}`" for k, o in m["options"].items() if o)
              for row, m in doc["rows"].items()]
    lines += [f"- note: {n}" for n in doc["notes"]]
    return "\n".join(lines) + "\n"


def plot(doc: dict[str, Any], path: Path) -> None:
    """Grouped bars of our success rates with their intervals; the paper's rates as black diamonds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows, cols = list(doc["cells"]), list(dict.fromkeys(sc for row in doc["cells"].values() for sc in row))
    width = 0.8 / len(rows)
    fig, ax = plt.subplots(figsize=(3.4 + 1.6 * len(cols), 3.8))
    x = np.arange(len(cols))
    for i, row in enumerate(rows):
        cells = [doc["cells"][row].get(c) for c in cols]
        rate = np.array([c["success_rate"] if c else np.nan for c in cells])
        lo = np.array([c["success_ci95"][0] if c else np.nan for c in cells])
        hi = np.array([c["success_ci95"][1] if c else np.nan for c in cells])
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(pos, rate, width * 0.9, label=f"{_label(row, doc)} (ours)")
        for p, r, a, b in zip(pos, rate, lo, hi, strict=True):
            ax.errorbar([p], [r], yerr=[[r - a], [b - r]], fmt="none", ecolor="0.2", capsize=3)
        theirs = doc["paper"]["successes"].get(row, {})
        paper = [theirs[c] / doc["paper"]["trials"] if c in theirs else np.nan for c in cols]
        ax.plot(pos, paper, "kD", ms=5, label="paper" if i == 0 else None)
    ax.set_xticks(x, [_label(c) for c in cols])
    ax.set_ylim(0, 1.25)  # room for the legend above the bars
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("success rate (Wilson 95 %)")
    ax.set_title(f"{doc['title']} on the twin, {doc['backends_kind']} backends, {doc['trials']} trials per cell",
                 fontsize=9)
    ax.legend(fontsize=7, ncol=len(rows) + 1, loc="upper center")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(doc: dict[str, Any], out: Path, name: str) -> None:
    """``<out>/<name>.json``, ``.md`` and ``.png``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(json_safe(doc), indent=2) + "\n")
    (out / f"{name}.md").write_text(markdown(doc))
    plot(doc, out / f"{name}.png")
