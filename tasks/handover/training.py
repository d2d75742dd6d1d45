"""The handover for ``wtfg train handover`` (registered in :data:`wtfg.learning.TRAINABLE`).

``ld``: record 10 scripted-expert demonstrations (unless ``out/demos/demos.npz`` exists) and fit
the per-arm LD selector to their NNLS soft labels (:func:`wtfg.tasks.handover.learned.train_ld`).
The paper's RL selector and the end-to-end baselines take 5·10⁶ environment steps (table
``tab:handover_rl_settings``); at about 27 closed-loop steps/s on 2 cores that is two days, so they
are not offered here.
"""

from __future__ import annotations

from pathlib import Path

from wtfg.learning import TaskTraining

DEMO_EPISODES = 10
_SLOW = ("needs ~5e6 environment steps (paper table tab:handover_rl_settings): about two days at the ~27 "
         "closed-loop steps/s of 2 CPU cores")


def _ld(out, seed: int, progress: bool) -> dict:
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.experiment import RunConfig, record_demos
    from wtfg.tasks.handover.learned import train_ld

    demos = Path(out) / "demos"
    if not (demos / "demos.npz").exists():
        record_demos(EnvConfig(), RunConfig(episodes=DEMO_EPISODES, seed=1000 * seed, log=False, plots=0), demos,
                     progress=progress)
    return train_ld(demos, out, seed, progress)


TRAINING = TaskTraining(name="handover", ld=_ld,
                        unavailable={m: _SLOW for m in ("rl", "mlp", "rnn", "mamba", "transformer")})
