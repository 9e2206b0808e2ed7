"""A training run's curves, drawn from its ``history.jsonl``: the losses and similarities of every
step, and the validation AP of every validation, so that a run is read at a glance.

``aircode-db train --out RUN`` writes ``RUN/training_curves.png`` at every validation and at the end;
``aircode-db plot-training RUN`` (``plot_training_curves(RUN / "history.jsonl", path)``) draws it for any run.
"""

from __future__ import annotations

import json
from pathlib import Path

# The eval's figures are written the same way (plots loads matplotlib lazily).
from ..evaluation.plots import write_figure

LOSSES = ("total", "positive", "negative", "sparse", "dense")
SIMILARITIES = ("positive_score", "hardest_negative_score", "negative_score")


def read_history(path: Path) -> tuple[list[dict], list[dict]]:
    """(step records, validation records) of a history.jsonl in step order. A resumed run appends the
    steps it replays after its last checkpoint again: the last record of a step wins. A torn last line
    (a run killed mid-write) is skipped."""
    steps: dict[int, dict] = {}
    validations: dict[int, dict] = {}
    for line in Path(path).read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if not isinstance(record, dict) or "step" not in record:
            continue
        into = validations if record.get("type") == "validation" else steps if record.get("type") == "step" else None
        if into is not None:
            into[int(record["step"])] = record
    return [steps[s] for s in sorted(steps)], [validations[s] for s in sorted(validations)]


def validation_series(validations: list[dict]) -> dict[str, list[float]]:
    """Each validation set's AP over the validations ({"ap": [...], "box_ap": [...], ...}), with the
    trainer's selection figure; a set missing from some validation is left out."""
    if not validations:
        return {}
    keys = [k for k in validations[0] if (k == "ap" or k.endswith("_ap") or k == "selection")]
    return {k: [float(v[k]) for v in validations] for k in keys if all(isinstance(v.get(k), (int, float)) for v in validations)}


def moving_average(values: list[float], window: int) -> list[float]:
    """The mean of each value and the up to ``window - 1`` before it (a step's loss is noisy)."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def plot_training_curves(history: Path, path: Path, window: int = 10) -> Path | None:
    """Draw ``history`` (a run's history.jsonl) into ``path``: the loss terms per step (thin) with their
    ``window``-step moving average, the positive and hardest-negative similarities, and every
    validation set's AP. None (nothing written) when the history holds neither a step nor a validation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, validations = read_history(history)
    if not steps and not validations:
        return None
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    x = [s["step"] for s in steps]
    for ax, keys, title in ((axes[0], LOSSES, "loss terms (weighted sum: total)"),
                            (axes[1], SIMILARITIES, "similarities in the batch")):
        for i, key in enumerate(k for k in keys if steps and all(k in s for s in steps)):
            values = [float(s[key]) for s in steps]
            ax.plot(x, values, color=palette[i % len(palette)], alpha=0.25, linewidth=0.8)
            ax.plot(x, moving_average(values, window), color=palette[i % len(palette)], linewidth=1.5, label=key)
        ax.set_title(title if steps else f"{title}: no steps yet", fontsize=9)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if steps:
            ax.legend(fontsize=7)
    if steps and all(s.get("total", 0) > 0 for s in steps):
        axes[0].set_yscale("log")
    vx = [v["step"] for v in validations]
    for i, (key, values) in enumerate(validation_series(validations).items()):
        selection = key == "selection"
        axes[2].plot(vx, values, "--" if selection else "o-", color="black" if selection else palette[i % len(palette)],
                     markersize=3, linewidth=1.2, label=key)
    axes[2].set_title("validation AP per set (selection: what picks the best checkpoint)" if validations
                      else "no validation", fontsize=9)
    axes[2].set_xlabel("step")
    axes[2].grid(alpha=0.3)
    if validations:
        axes[2].legend(fontsize=7)
    return write_figure(fig, path, dpi=100)
