"""`wtfg evidence TASK`: task recordings in, the policy classes' evidence out."""

from __future__ import annotations

import json

import numpy as np
import pytest
from wtfg.evidence.tasks import search_dataset

from wtfg.cli import main


def _fake_search_demos(path, n=40, m=3, seed=0):
    """Demos shaped like `wtfg demos search` writes: the label is the goal with the largest gradient."""
    rng = np.random.default_rng(seed)
    grads = rng.normal(size=(n, m, 2))
    avail = rng.random((n, m)) > 0.2
    avail[:, 0] = True
    norms = np.where(avail, np.linalg.norm(grads, axis=2), -1)
    label = norms.argmax(1)
    label[:3] = -1  # steps without a label are skipped
    np.savez(path / "demos.npz", episode=np.zeros(n), step=np.arange(n), ground_label=label, ground_path=label,
             drone_path=np.zeros(n), gradients=grads, available=avail, ground=rng.normal(size=(n, 2)),
             drone=rng.normal(size=(n, 2)), occupancy=rng.random((n, 16)), sensor_noise=np.full(n, 0.01))


def test_search_demos_become_labelled_decisions(tmp_path):
    _fake_search_demos(tmp_path)
    data = search_dataset(tmp_path)
    assert len(data) == 37 and data.gradients.shape == (37, 3, 2) and data.raw.shape == (37, 20)
    assert bool(data.available[np.arange(37), data.choices].all())  # the expert chose available goals
    with pytest.raises(FileNotFoundError, match="wtfg demos search"):
        search_dataset(tmp_path / "missing")


def test_cli_writes_the_evidence_table_and_curve(tmp_path, capsys):
    _fake_search_demos(tmp_path)
    out = tmp_path / "ev"
    assert main(["evidence", "search", "--data", str(tmp_path), "--out", str(out), "--sizes", "15"]) == 0
    table = json.loads((out / "evidence.json").read_text())
    text = json.dumps(table)
    for name in ("structure-only", "world/task", "end-to-end"):
        assert name in text
    assert (out / "evidence_curve.png").stat().st_size > 1000 and (out / "evidence.md").is_file()
    assert "ranking:" in capsys.readouterr().out
    assert main(["evidence", "search", "--data", str(tmp_path / "none"), "--out", str(out)]) == 2
