"""The learned task factor of the handover: the LD selector over each arm's candidates.

Appendix B.2 and E.3: a per-arm MLP of width 32 (:class:`wtfg.modulator.ArmSelector`) scores one
arm's candidates from that arm's features — the seven candidate directions, their validity mask,
the real paths' gated gradient norms (:meth:`Candidates.features`) and the graph state
(:func:`arm_context`) — with invalid candidates masked before the softmax. It is trained by
cross-entropy on soft labels (:func:`wtfg.supervised.fit_selector`: class-weighted, Adam, cosine
schedule, 80/20 episode split); :mod:`.training` makes the labels.

Two departures from the paper's selector, both found necessary here:

* **An eighth choice, "stay"** (:data:`STAY`: no displacement this step). The expert holds still
  for long stretches (closing a gripper, holding the object at the handover point while the
  receiver descends, the receiver holding it), and every one of the seven candidates moves the arm
  at the controller's full speed; without "stay" the selector turns those steps into fast motion in
  an arbitrary direction. The soft label splits each demonstrated command into "move along the NNLS
  mixture" and "stay" by its speed (:func:`stay_label`). The world factor's candidates are
  unchanged; "stay" is the controller's existing zero command.
* **The context carries what the expert's decisions depend on**: besides the own and teammate
  end-effector, the object, the grasp, reach, obstacle-distance and proximity estimates and the arm
  id (the paper's graph state), also the teammate's grasp and reach, both arms' distances to their
  grasp points, and the reference obstacle's box (the obstacle AABB sensor's first box) with the
  object's position relative to it — where the handover point lies.

As a policy (:class:`SelectorPolicy`) it stays where "stay" has more than half the probability
and otherwise takes the most likely candidate (the moving share of a label is often split over
two or three candidates, each less likely than "stay" though moving is the more likely); the
handover controller executes it, with the same gripper logic as AICON's policy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from wtfg.tasks.handover.candidates import CANDIDATE_NAMES, arm_candidates
from wtfg.tasks.handover.controller import ControllerConfig, HandoverController
from wtfg.tasks.handover.graph import name
from wtfg.tasks.handover.layout import ARMS
from wtfg.tasks.handover.policies import StepRecord

from wtfg.modulator import ArmSelector

STAY = len(CANDIDATE_NAMES)
"""Index of the "stay" choice (zero displacement), after the seven candidates."""
CHOICES = STAY + 1
CONTEXT = 3 * 5 + 8 + 1
"""Length of :func:`arm_context`."""
FEATURES = 31 + CONTEXT  # Candidates.features() + arm_context()


def reference_box(graph) -> np.ndarray:
    """``(6,)`` centre and half-size of the reference obstacle as the graph's AABB sensor last read it."""
    z = graph.last_measurements
    if z is None or z.get("obstacles") is None:
        raise ValueError("the handover selector needs the obstacle AABB measurement: step the graph first")
    return z["obstacles"].reshape(-1)[:6].numpy()


def arm_context(beliefs, arm_index: int, box: np.ndarray) -> np.ndarray:
    """``(CONTEXT,)`` the graph-state context of one arm (``box``: :func:`reference_box`)."""
    if arm_index not in (0, 1):
        raise ValueError(f"arm_index must be 0 (giver) or 1 (receiver), got {arm_index}")
    box = np.asarray(box, float).reshape(6)
    s, o = ("g", "r") if arm_index == 0 else ("r", "g")
    b = {k: v.mean.numpy() for k, v in beliefs.items()}
    return np.concatenate([b[f"ee_{s}"], b[f"ee_{o}"], b["object"], b["object"] - box[:3], box[3:],
                           b[f"dist_{s}"], b[f"dist_{o}"], b[f"grasp_{s}"], b[f"grasp_{o}"], b[f"reach_{s}"],
                           b[f"reach_{o}"], b[f"obsdist_{s}"], b[f"prox_{s}"], [arm_index]])


def arm_inputs(graph, result, arm_index: int, candidates=None) -> tuple[np.ndarray, np.ndarray, object]:
    """``(features (FEATURES,), mask (CHOICES,), candidates)`` of one arm at a graph step."""
    cand = candidates if candidates is not None else arm_candidates(result, ARMS[arm_index])
    x = np.concatenate([cand.features(), arm_context(result.beliefs, arm_index, reference_box(graph))])
    mask = np.concatenate([cand.valid.numpy(), [True]])
    return x, mask, cand


def stay_label(label: np.ndarray | None, command: np.ndarray, gains: np.ndarray, speed: float) -> np.ndarray | None:
    """``(CHOICES,)`` soft label of a demonstrated ``command``: move along ``label`` or stay, by speed.

    ``label`` is the NNLS direction label over the seven candidates (``None`` or all zero when the
    candidates do not explain the direction), ``gains`` their speed scales, ``speed`` the
    controller's speed. The moving share is the demonstrated speed over what the label's mixture
    executes, ``m = min(1, ‖command‖ / (speed · Σ label·gains))``; the rest goes to "stay". An
    unexplained direction is labelled "stay" when the command is slow (under 0.1·speed), else
    ``None`` (the step is not used).
    """
    mag = float(np.linalg.norm(command))
    out = np.zeros(CHOICES)
    if label is None or float(np.sum(label)) < 0.5:
        if mag < 0.1 * speed:
            out[STAY] = 1.0
            return out
        return None
    executed = speed * float(np.dot(label, gains))
    m = 1.0 if executed <= 0 else min(1.0, mag / executed)
    out[:STAY] = m * np.asarray(label, float)
    out[STAY] = 1.0 - m
    return out


def selector() -> ArmSelector:
    """A fresh LD selector (seven candidates and "stay")."""
    return ArmSelector(FEATURES, candidates=CHOICES)


class SelectorPolicy:
    """A trained :class:`ArmSelector` as a handover action rule (``(graph, result, previous) -> actions``)."""

    def __init__(self, model: ArmSelector, controller: ControllerConfig | None = None):
        self.model = model.eval()
        self.controller = HandoverController(controller or ControllerConfig())
        self.records: list[StepRecord] = []

    def reset(self, frame=None) -> None:
        """Start an episode (``frame``: its first frame, unused)."""
        self.controller.reset()
        self.records = []

    def choose(self, graph, result, arm_index: int):
        """``(candidate index or None for "stay"/nothing valid, candidates)`` of one arm."""
        x, mask, cand = arm_inputs(graph, result, arm_index)
        if not bool(cand.valid.any()):
            return None, cand
        with torch.no_grad():
            p = self.model(torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(mask)).exp()
        if float(p[STAY]) > 0.5:  # the label's "stay" share: hold still when moving is the less likely
            return None, cand
        return int(p[:STAY].argmax()), cand

    def __call__(self, graph, result, previous):
        rec = StepRecord(result.step)
        out = {}
        for i, arm in enumerate(ARMS):
            choice, cand = self.choose(graph, result, i)
            out[name("disp", arm)] = self.controller.displacement(cand, choice)
            out[name("grip", arm)] = self.controller.grip(result, arm)
            rec.candidates[arm], rec.choice[arm] = cand, choice
            rec.commands[arm] = out[name("disp", arm)].numpy()
        self.records.append(rec)
        return out


def demo_arrays(data: str | Path) -> dict:
    """The labelled rows of ``wtfg train handover --method ld`` (``rows.npz``) as tensors.

    Keys: ``inputs`` ``(N, FEATURES)``, ``valid`` ``(N, CHOICES)``, ``labels`` ``(N, CHOICES)``,
    ``episodes`` ``(N,)``.
    """
    path = Path(data) / "rows.npz" if Path(data).is_dir() else Path(data)
    if not path.is_file():
        raise FileNotFoundError(f"no {path}: collect labelled rows with wtfg.tasks.handover.training.collect "
                                "(or `wtfg train handover --method ld --out DIR`, which writes DIR/rows.npz)")
    d = np.load(path)
    if d["inputs"].shape[1] != FEATURES:
        raise ValueError(f"{path} has {d['inputs'].shape[1]} features per row, the selector takes {FEATURES}: "
                         "recollect the rows with this version")
    return {"inputs": torch.as_tensor(d["inputs"], dtype=torch.float32),
            "valid": torch.as_tensor(d["valid"], dtype=torch.bool),
            "labels": torch.as_tensor(d["labels"], dtype=torch.float32),
            "episodes": torch.as_tensor(d["episode"])}


def fit_ld(arrays: dict, seed: int = 0, epochs: int = 200, lr: float = 3e-3, progress: bool = False):
    """A fresh selector fitted to ``arrays`` (:func:`demo_arrays`); returns ``(model, last epoch's metrics)``."""
    from wtfg.supervised import SupervisedConfig, fit_selector

    torch.manual_seed(seed)
    model = selector()
    history = fit_selector(model, (arrays["inputs"], arrays["valid"]), arrays["labels"], arrays["episodes"],
                           SupervisedConfig(epochs=epochs, lr=lr, batch=128, seed=seed), progress=progress)
    return model.eval(), history[-1]


def save_ld(model: ArmSelector, out: str | Path) -> Path:
    """Write ``out/model.pt`` (loadable by ``--policy ld --checkpoint``)."""
    from wtfg.checkpoint import save_checkpoint

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out / "model.pt", {"task": "handover", "method": "ld", "spec": {"kind": "modulator"},
                                       "state_dict": model.state_dict()})
    return out / "model.pt"


def train_ld(data, out, seed: int = 0, progress: bool = False, epochs: int = 200, lr: float = 3e-3) -> dict:
    """Fit the LD selector to the rows in ``data`` (:func:`demo_arrays`); writes ``out/model.pt``; returns a record."""
    a = demo_arrays(data)
    model, last = fit_ld(a, seed, epochs, lr, progress)
    save_ld(model, out)
    return {"samples": len(a["labels"]), "episodes": int(len(torch.unique(a["episodes"]))), "epochs": epochs, "lr": lr,
            "val_loss": last["val_loss"], "val_accuracy": last["val_accuracy"]}
