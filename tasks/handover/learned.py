"""The learned task factor of the handover: the LD selector over each arm's seven candidates.

Appendix B.2 and E.3: a per-arm MLP of width 32 (:class:`wtfg.modulator.ArmSelector`) scores the
seven candidate directions of one arm from that arm's features — the candidates themselves, their
validity mask, the real paths' gated gradient norms (:meth:`Candidates.features`) and the graph
state (own and teammate end-effector, object, grasp, reach, obstacle distance and proximity
estimates, the arm id; as ``wtfg demos handover`` records them) — with invalid candidates masked
before the softmax. It is trained by cross-entropy on the demonstrations' NNLS soft labels
(:func:`wtfg.supervised.fit_selector`: class-weighted, Adam, cosine schedule, 80/20 episode split;
200 epochs at 3e-3 rather than the paper's 50 at 1e-3, which left the validation accuracy at 0.50
on 10 demonstrations here against 0.69). As a policy (:class:`SelectorPolicy`) it picks the most
likely valid candidate per arm; the handover controller executes it, with the same gripper logic
as AICON's policy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from wtfg.tasks.handover.candidates import arm_candidates
from wtfg.tasks.handover.controller import ControllerConfig, HandoverController
from wtfg.tasks.handover.graph import name
from wtfg.tasks.handover.layout import ARMS
from wtfg.tasks.handover.policies import StepRecord

from wtfg.modulator import ArmSelector

FEATURES = 31 + 14  # Candidates.features() + the graph-state context of record_demos


def arm_context(beliefs, arm_index: int) -> np.ndarray:
    """The graph-state context of one arm (the order ``wtfg demos handover`` stores)."""
    s, o = ("g", "r") if arm_index == 0 else ("r", "g")
    b = {k: v.mean.numpy() for k, v in beliefs.items()}
    return np.concatenate([b[f"ee_{s}"], b[f"ee_{o}"], b["object"], b[f"grasp_{s}"], b[f"reach_{s}"],
                           b[f"obsdist_{s}"], b[f"prox_{s}"], [arm_index]])


def selector() -> ArmSelector:
    """A fresh LD selector."""
    return ArmSelector(FEATURES)


class SelectorPolicy:
    """A trained :class:`ArmSelector` as a handover action rule (``(graph, result, previous) -> actions``)."""

    def __init__(self, model: ArmSelector, controller: ControllerConfig | None = None):
        self.model = model.eval()
        self.controller = HandoverController(controller or ControllerConfig())
        self.records: list[StepRecord] = []

    def reset(self, scenario=None, seed: int | None = None) -> None:
        """Start an episode."""
        self.controller.reset()
        self.records = []

    def __call__(self, graph, result, previous):
        rec = StepRecord(result.step)
        out = {}
        for i, arm in enumerate(ARMS):
            cand = arm_candidates(result, arm)
            choice = None
            if bool(cand.valid.any()):
                x = torch.as_tensor(np.concatenate([cand.features(), arm_context(result.beliefs, i)]),
                                    dtype=torch.float32)
                with torch.no_grad():
                    choice = int(self.model(x, cand.valid).argmax())
            out[name("disp", arm)] = self.controller.displacement(cand, choice)
            out[name("grip", arm)] = self.controller.grip(result, arm)
            rec.candidates[arm], rec.choice[arm] = cand, choice
            rec.commands[arm] = out[name("disp", arm)].numpy()
        self.records.append(rec)
        return out


def demo_arrays(demos: str | Path) -> dict:
    """``demos.npz`` of ``wtfg demos handover`` as tensors: inputs, masks, soft labels, episodes."""
    path = Path(demos) / "demos.npz" if Path(demos).is_dir() else Path(demos)
    if not path.is_file():
        raise FileNotFoundError(f"no {path}: record demonstrations with `wtfg demos handover --out DIR`")
    d = np.load(path)
    keep = d["label"].sum(1) > 0.5  # rows whose command the candidates explain at all
    x = torch.as_tensor(np.concatenate([d["features"], d["context"]], axis=1)[keep], dtype=torch.float32)
    return {"inputs": x, "valid": torch.as_tensor(d["valid"][keep], dtype=torch.bool),
            "labels": torch.as_tensor(d["label"][keep], dtype=torch.float32),
            "episodes": torch.as_tensor(d["episode"][keep])}


def train_ld(demos, out, seed: int = 0, progress: bool = False, epochs: int = 200, lr: float = 3e-3) -> dict:
    """Fit the LD selector to the soft labels in ``demos``; writes ``out/model.pt``; returns the record."""
    from wtfg.checkpoint import save_checkpoint
    from wtfg.supervised import SupervisedConfig, fit_selector

    a = demo_arrays(demos)
    torch.manual_seed(seed)
    model = selector()
    history = fit_selector(model, (a["inputs"], a["valid"]), a["labels"], a["episodes"],
                           SupervisedConfig(epochs=epochs, lr=lr, batch=128, seed=seed), progress=progress)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out / "model.pt", {"task": "handover", "method": "ld", "spec": {"kind": "modulator"},
                                       "state_dict": model.state_dict()})
    last = history[-1]
    return {"samples": len(a["labels"]), "episodes": int(len(torch.unique(a["episodes"]))), "epochs": epochs, "lr": lr,
            "val_loss": last["val_loss"], "val_accuracy": last["val_accuracy"]}
