"""`wtfg evidence TASK`: task recordings in, the policy classes' evidence out."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from wtfg.tasks.search.evidence import search_dataset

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


# --- pressure plate -------------------------------------------------------------------------------------------------

def _fake_pp_demos(path, episodes=2, steps=8, robots=3, seed=0):
    """Demos with the field layout of `wtfg demos pressure-plate`: rows (episode, step, robot), robot fastest.

    The label is the steepest available goal, except in the first row of every step, which picks an
    unavailable goal where there is one (those rows must be dropped).
    """
    from wtfg.tasks.pressure_plate.knn import FEATURES

    rng = np.random.default_rng(seed)
    m = episodes * steps * robots
    episode = np.repeat(np.arange(episodes), steps * robots)
    step = np.tile(np.repeat(np.arange(steps), robots), episodes)
    robot = np.tile(np.arange(robots), episodes * steps)
    feats = rng.normal(size=(m, len(FEATURES)))
    avail = rng.random((m, 4)) > 0.3
    avail[:, 2] = True
    grads = rng.normal(scale=1e-3, size=(m, 4, 2)) * avail[:, :, None]  # raw gradients are small (~1e-3 here)
    label = np.where(avail, np.linalg.norm(grads, axis=2), -1).argmax(1)
    first = robot == 0
    unavailable = np.flatnonzero(first & ~avail.all(1))
    label[unavailable] = np.argmin(avail[unavailable], axis=1)
    np.savez_compressed(path / "demos.npz", episode=episode, step=step, robot=robot, label=label, path=label,
                        features=feats, gradients=grads, available=avail, stage=np.zeros(m, int))
    return dict(episode=episode, step=step, robot=robot, label=label, features=feats, gradients=grads,
                available=avail, dropped=unavailable)


def test_pressure_plate_demos_become_target_choices(tmp_path):
    from wtfg.tasks.pressure_plate.evidence import pressure_plate_dataset

    d = _fake_pp_demos(tmp_path)
    data = pressure_plate_dataset(tmp_path)
    keep = np.setdiff1d(np.arange(len(d["label"])), d["dropped"])
    assert len(d["dropped"]) > 0 and len(data) == len(keep)
    assert data.choices.tolist() == d["label"][keep].tolist()
    assert bool(data.available[np.arange(len(data)), data.choices].all())
    assert data.gradients.shape == (len(keep), 4, 2) and data.context.shape == (len(keep), 12)
    norms = data.gradients.norm(dim=2)[data.available]
    assert abs(float(norms[norms > 0].median()) - 1.0) < 1e-9  # one global scale: unit median norm
    ratio = data.gradients[data.available] / torch.as_tensor(d["gradients"][keep])[data.available]
    assert torch.allclose(ratio, ratio.flatten()[0].expand_as(ratio))  # ...the same constant everywhere
    assert torch.allclose(data.context.mean(0), torch.zeros(12, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(data.context.std(0, unbiased=False), torch.ones(12, dtype=torch.float64))
    assert len(pressure_plate_dataset(tmp_path, max_rows=5)) == 5


def test_pressure_plate_raw_observation_holds_the_teammates_positions(tmp_path):
    from wtfg.tasks.pressure_plate.evidence import pressure_plate_raw

    d = _fake_pp_demos(tmp_path, robots=3)
    raw = pressure_plate_raw(d)
    assert raw.shape == (len(d["label"]), 1 + 2 * 3 + 7)
    f = d["features"]
    for row in (0, 4, 17, len(raw) - 1):
        same = np.flatnonzero((d["episode"] == d["episode"][row]) & (d["step"] == d["step"][row]))
        mates = [j for j in same if d["robot"][j] != d["robot"][row]]
        expected = np.concatenate([[(2 * d["robot"][row] + 1) / 6], f[row, :2], *(f[j, :2] for j in mates),
                                   f[row, 2:9]])
        assert np.allclose(raw[row], expected)


def test_pressure_plate_reader_rejects_bad_recordings(tmp_path):
    from wtfg.tasks.pressure_plate.evidence import pressure_plate_dataset

    with pytest.raises(FileNotFoundError, match="wtfg demos pressure-plate"):
        pressure_plate_dataset(tmp_path / "missing")
    d = _fake_pp_demos(tmp_path, episodes=1, steps=2)
    d["available"][:] = False
    d["available"][:, 3] = True
    d["label"][:] = 0  # every labelled goal unavailable
    np.savez(tmp_path / "demos.npz", **{k: v for k, v in d.items() if k != "dropped"})
    with pytest.raises(ValueError, match="no row whose labelled goal is available"):
        pressure_plate_dataset(tmp_path)
    _fake_search_demos(tmp_path)  # another task's file in the folder
    with pytest.raises(ValueError, match="not a `wtfg demos pressure-plate` recording"):
        pressure_plate_dataset(tmp_path)


# --- handover -------------------------------------------------------------------------------------------------------

def _fake_handover_demos(path, n=30, seed=0):
    """Demos with the field layout of `wtfg demos handover` (experiment.record_demos); the last 2 rows unexplained."""
    rng = np.random.default_rng(seed)
    valid = rng.random((n, 7)) > 0.3
    valid[:, 3:] = True
    directions = rng.normal(size=(n, 7, 3))
    directions /= np.linalg.norm(directions, axis=2, keepdims=True)
    directions *= valid[:, :, None]
    real_norms = rng.uniform(1e-8, 1e-5, size=(n, 3)) * valid[:, :3]
    features = np.concatenate([directions.reshape(n, 21), valid.astype(float), real_norms], axis=1)
    weights = rng.random((n, 7)) * valid
    label = weights / weights.sum(1, keepdims=True)
    weights[-2:], label[-2:] = 0.0, 0.0
    context = rng.normal(size=(n, 14))
    context[:, -1] = np.arange(n) % 2  # the arm id
    np.savez_compressed(path / "demos.npz", episode=np.zeros(n, int), step=np.arange(n) // 2, arm=np.arange(n) % 2,
                        success=np.ones(n, bool), directions=directions, valid=valid, features=features,
                        context=context, command=rng.normal(size=(n, 3)), weights=weights, label=label,
                        residual=np.zeros(n))
    return dict(directions=directions, valid=valid, real_norms=real_norms, label=label, context=context)


def test_handover_demos_become_candidate_choices(tmp_path):
    from wtfg.tasks.handover.evidence import handover_dataset

    d = _fake_handover_demos(tmp_path)
    data = handover_dataset(tmp_path)
    assert len(data) == 28  # the two rows the candidates do not explain are dropped
    assert data.choices.tolist() == d["label"][:28].argmax(1).tolist()  # argmax of the soft label
    assert data.gradients.shape == (28, 7, 3) and data.context.shape == (28, 45) and data.raw.shape == (28, 14)
    assert data.available.tolist() == d["valid"][:28].tolist()
    g = data.gradients.numpy()
    assert np.all(g[:, 3:] == 0)  # nullspace candidates: zero directional derivative
    expected = -d["directions"][:28, :3] * d["real_norms"][:28, :, None]  # ∇ = -(unit descent direction)·‖∇‖
    scale = np.median(np.linalg.norm(expected, axis=2)[d["valid"][:28, :3]])
    assert np.allclose(g[:, :3] * scale, expected)
    assert np.allclose(data.raw.numpy().std(0), 1.0)


def test_handover_reader_rejects_bad_recordings(tmp_path):
    from wtfg.tasks.handover.evidence import handover_dataset

    with pytest.raises(FileNotFoundError, match="wtfg demos handover"):
        handover_dataset(tmp_path / "missing")
    _fake_handover_demos(tmp_path, n=4)
    with np.load(tmp_path / "demos.npz") as z:
        arrays = dict(z)
    arrays["label"][:] = 0.0
    np.savez(tmp_path / "demos.npz", **arrays)
    with pytest.raises(ValueError, match="no row whose demonstrated direction the candidates explain"):
        handover_dataset(tmp_path)
    _fake_pp_demos(tmp_path)
    with pytest.raises(ValueError, match="not a `wtfg demos handover` recording"):
        handover_dataset(tmp_path)


# --- wtfg evidence on both ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("task", ["pressure-plate", "handover"])
def test_cli_evidence_on_pressure_plate_and_handover(task, tmp_path, capsys):
    (_fake_pp_demos if task == "pressure-plate" else _fake_handover_demos)(tmp_path)
    out = tmp_path / "ev"
    sizes = "12" if task == "pressure-plate" else "1000"  # the handover curve: the full table alone (faster)
    assert main(["evidence", task, "--data", str(tmp_path), "--out", str(out), "--sizes", sizes,
                 "--max-rows", "24"]) == 0
    table = json.loads((out / "evidence.json").read_text())
    names = [r["name"] for r in table["reports"]]
    assert {"structure-only", "world/task", "end-to-end"} <= set(names)
    for r in table["reports"]:
        assert abs(r["log_evidence"] - r["log_likelihood"] - r["log_occam"]) < 1e-6 * (1 + abs(r["log_evidence"]))
    curve = json.loads((out / "evidence_curve.json").read_text())
    assert curve["sizes"] == ([12, 24] if task == "pressure-plate" else [24]) and table["reports"][0]["n"] == 24
    assert curve["tables"][-1]["ranking"] == table["ranking"]  # the full table is the curve's last one
    if task == "pressure-plate":  # the labels are the steepest available goal: AICON's rule explains them best
        assert table["ranking"][0] == "structure-only"
    assert (out / "evidence_curve.png").stat().st_size > 1000 and (out / "evidence.md").is_file()
    assert "ranking:" in capsys.readouterr().out
    assert main(["evidence", task, "--data", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert f"wtfg demos {task}" in capsys.readouterr().err


# --- real recordings (slow) -----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_pressure_plate_reader_on_a_recorded_episode(tmp_path):
    from wtfg.tasks.pressure_plate.evidence import pressure_plate_dataset

    assert main(["demos", "pressure-plate", "--episodes", "1", "--max-steps", "40", "--out", str(tmp_path),
                 "--quiet"]) == 0
    with np.load(tmp_path / "demos.npz") as z:
        label, available = z["label"], z["available"]
    data = pressure_plate_dataset(tmp_path)
    kept = available[np.arange(len(label)), label]
    assert len(data) == int(kept.sum()) > 0 and data.choices.tolist() == label[kept].tolist()
    assert data.raw.shape[1] == 1 + 2 * 3 + 7  # three ground robots by default


@pytest.mark.slow
def test_handover_reader_on_a_recorded_episode(tmp_path):
    pytest.importorskip("robosuite")
    from wtfg.tasks.handover.evidence import handover_dataset

    assert main(["demos", "handover", "--episodes", "1", "--horizon", "30", "--out",
                 str(tmp_path), "--quiet"]) == 0
    with np.load(tmp_path / "demos.npz") as z:
        label, feats = z["label"], z["features"]
    data = handover_dataset(tmp_path)
    keep = label.sum(1) > 0.5
    assert len(data) == int(keep.sum()) > 0
    assert bool(data.available[torch.arange(len(data)), data.choices].all())
    norms = data.gradients[:, :3].norm(dim=2).numpy()  # proportional to the recorded real gradient norms
    ref = feats[keep, -3:]
    scale = norms[ref > 0] / ref[ref > 0]
    assert np.allclose(scale, scale[0])
    assert main(["evidence", "handover", "--data", str(tmp_path), "--out", str(tmp_path / "ev"), "--sizes", "20"]) == 0


def test_world_task_law_on_three_dimensional_gradients():
    """The handover's gradients are 3-D: the admissible law a = -Ξ Σ κ_p ∇^p with a 3×3 Ξ, by hand."""
    from wtfg.evidence.classes import StructureOnly, WorldTask
    from wtfg.evidence.dataset import PolicyDataset

    g = torch.Generator().manual_seed(0)
    grads = torch.randn(5, 4, 3, generator=g, dtype=torch.float64)
    avail = torch.tensor([[True, True, False, True]] * 5)
    data = PolicyDataset(context=torch.zeros(5, 1), actions=torch.zeros(5, 3), gradients=grads, available=avail)
    policy = WorldTask("continuous", "none")
    layout = policy.layout(data)
    assert layout.dim == 4 + 6  # κ logits + the upper triangle of a symmetric 3×3 matrix
    theta = 0.3 * torch.randn(layout.dim, generator=g, dtype=torch.float64)
    z = theta[:4].masked_fill(~avail[0], float("-inf"))
    kappa = torch.softmax(z, 0)
    s = torch.zeros(3, 3, dtype=torch.float64)
    iu = torch.triu_indices(3, 3)
    s[iu[0], iu[1]] = theta[4:]
    s[iu[1], iu[0]] = theta[4:]
    expected = -(torch.linalg.matrix_exp(s) @ (kappa[:, None] * grads).sum(1).T).T
    assert torch.allclose(policy.predict(theta, data), expected)
    steepest = grads.norm(dim=2).masked_fill(~avail, -1).argmax(1)
    best = grads[torch.arange(5), steepest]
    assert torch.allclose(StructureOnly().predict(torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64), data),
                          -torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64) * best)
