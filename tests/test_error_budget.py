"""The ``error_budget`` stage on a tiny dataset: one row per nuisance, each a twin of the original."""

import json

import pytest
from helpers import composed

from phase_rl.evaluation.error_budget import NUISANCES, evaluate_error_budget
from phase_rl.run import Run


@pytest.mark.slow
def test_the_error_budget_scores_every_twin_and_separates_the_labels(tmp_path):
    cfg = composed("+experiment=error_budget", "data=tiny", "data.synthetic.duration_s=[8.0,8.0]",
                   f"data.cache_dir={tmp_path / 'cache'}")
    rows = evaluate_error_budget(cfg, Run(dir=tmp_path))
    assert list(rows)[: len(NUISANCES)] == list(NUISANCES) and len(rows) == len(NUISANCES) + 2
    for row in rows.values():
        assert set(row) == {"val", "test"} and all(0.0 <= value < 1.0 for value in row.values())
    # the twin without noise is another dataset: its error differs from the original's
    assert rows["measurement noise"] != rows["none removed"]
    assert rows["labels: drifting vs drift-free twin"]["val"] > 0.0
    saved = json.loads((tmp_path / "results.json").read_text())["error_budget"]["rows"]
    assert saved == rows and (tmp_path / "figures" / "error_budget.png").is_file()
    assert "| none removed |" in (tmp_path / "error_budget.md").read_text()
