"""A run's curves from its history.jsonl (training/curves.py)."""

from __future__ import annotations

import json

import pytest
from aircode_server.training.curves import (
    moving_average,
    plot_training_curves,
    read_history,
    validation_series,
)
from PIL import Image


def _history(path, records, torn=False):
    text = "".join(json.dumps(r) + "\n" for r in records)
    path.write_text(text + ('{"type": "step", "st' if torn else ""))
    return path


def _step(step, total):
    return {"type": "step", "step": step, "total": total, "positive": total / 2, "negative": total / 4, "sparse": 0.01,
            "dense": 0.02, "positive_score": 0.3, "hardest_negative_score": 0.2, "negative_score": 0.01}


def test_read_history_keeps_the_last_record_of_a_step_and_skips_a_torn_line(tmp_path):
    records = [{"type": "validation", "step": 0, "ap": 0.5, "box_ap": 0.4, "selection": 0.45},
               _step(1, 1.0), _step(2, 0.9), _step(3, 0.8),
               _step(2, 0.7), _step(3, 0.6),  # resumed from the checkpoint at step 1: steps 2 and 3 again
               {"type": "validation", "step": 3, "ap": 0.6, "box_ap": 0.5, "selection": 0.55}]
    steps, validations = read_history(_history(tmp_path / "history.jsonl", records, torn=True))
    assert [(s["step"], s["total"]) for s in steps] == [(1, 1.0), (2, 0.7), (3, 0.6)]
    assert [v["step"] for v in validations] == [0, 3]
    assert validation_series(validations) == {"ap": [0.5, 0.6], "box_ap": [0.4, 0.5], "selection": [0.45, 0.55]}
    # A set one validation lacks is left out rather than drawn with holes.
    assert validation_series([{"ap": 0.5, "frame_ap": 0.9}, {"ap": 0.6}]) == {"ap": [0.5, 0.6]}


def test_moving_average_over_the_values_so_far():
    assert moving_average([1.0, 3.0, 5.0, 7.0], 2) == pytest.approx([1.0, 2.0, 4.0, 6.0])
    assert moving_average([2.0, 4.0], 10) == pytest.approx([2.0, 3.0])


def test_plot_training_curves_draws_a_history_and_nothing_for_an_empty_one(tmp_path):
    records = [{"type": "validation", "step": 0, "ap": 0.5}, *(_step(s, 1.0 / s) for s in range(1, 30)),
               {"type": "validation", "step": 29, "ap": 0.7}]
    out = plot_training_curves(_history(tmp_path / "h.jsonl", records), tmp_path / "curves" / "c.png")
    with Image.open(out) as img:
        assert img.format == "PNG" and img.width > 1000
    only_validation = plot_training_curves(_history(tmp_path / "v.jsonl", records[:1]), tmp_path / "v.png")
    assert only_validation is not None and only_validation.is_file()  # a run at step 0: its validation alone
    assert plot_training_curves(_history(tmp_path / "e.jsonl", []), tmp_path / "e.png") is None
    assert not (tmp_path / "e.png").exists()


def test_plot_training_command_draws_a_run_folder_and_names_what_is_missing(tmp_path, capsys):
    from aircode_server.cli import main

    run = tmp_path / "run"
    run.mkdir()
    _history(run / "history.jsonl", [{"type": "validation", "step": 0, "ap": 0.5}, _step(1, 1.0)])
    assert main(["plot-training", str(run)]) == 0
    assert (run / "training_curves.png").is_file() and "wrote" in capsys.readouterr().out
    assert main(["plot-training", str(run / "history.jsonl"), "--out", str(tmp_path / "elsewhere.png")]) == 0
    assert (tmp_path / "elsewhere.png").is_file()
    assert main(["plot-training", str(tmp_path / "nothing")]) == 2
    assert "no history at" in capsys.readouterr().err
    _history(tmp_path / "empty.jsonl", [])
    assert main(["plot-training", str(tmp_path / "empty.jsonl")]) == 2
    assert "holds no step and no validation" in capsys.readouterr().err
