"""Vectorised rollouts of the task factor: ``B`` training environments, one batched graph, one policy call.

:class:`GraphModulatorEnv` is the base of the tasks' :class:`wtfg.ppo.ModulatorEnv` s whose
world factor is an AICON graph. A subclass says what happens *around* a graph step — start an
episode (:meth:`~GraphModulatorEnv.begin`), the warm-up commands, the modulator's view of a step
(:meth:`~GraphModulatorEnv.observe`), how a decision acts (:meth:`~GraphModulatorEnv.act`) —
and never steps the graph itself. Run alone (``reset``/``step``) the env steps its own GTSAM
graph; in a :class:`VectorModulatorEnv` the steps of ``B`` envs are one
:class:`wtfg.batched.BatchedGraph` step. One definition of the task's logic serves both.

:class:`VectorModulatorEnv` advances in *rounds*: every env with a frame waiting (warming up, or
after its last decision) has it stepped in one batched graph step per graph structure; the envs
whose observation is then ready are returned to the caller, who decides for all of them in one
policy call and hands each decision back (:meth:`~VectorModulatorEnv.act`). Episodes of different
lengths and warm-ups overlap freely: a finished env starts its next episode in the next round.
:meth:`wtfg.ppo.PPO.collect` drives it (see there for why the rollout does not depend on ``B``).
"""

from __future__ import annotations

import os
import pickle
from abc import ABC, abstractmethod
from collections.abc import Callable, Hashable, Mapping

import numpy as np

from wtfg.vector import step_frames

__all__ = ["GraphModulatorEnv", "ProcessVectorEnv", "VectorModulatorEnv"]


class GraphModulatorEnv(ABC):
    """A :class:`wtfg.ppo.ModulatorEnv` built on an AICON graph that it never steps itself (module docstring).

    After :meth:`begin`, :attr:`graph` is the episode's built graph and :attr:`world_key` names its
    structure among the env's worlds (envs made by the same factory share keys: equal keys, equal
    structures); :attr:`driver` is the episode's driver.
    """

    warmup: int = 0
    """Graph steps before the first decision, each followed by :meth:`warmup_actions` (the estimates settle)."""

    graph = None
    world_key: Hashable = None
    driver = None
    result = None
    """The graph's step result behind the current observation."""
    observation = None

    def world_key_for(self, seed: int) -> Hashable | None:
        """The :attr:`world_key` the episode of ``seed`` will have, where it is known before :meth:`begin`
        (``None``: not known; :class:`ProcessVectorEnv` then places episodes by slot)."""
        return None

    @abstractmethod
    def begin(self, seed: int):
        """Start the episode of ``seed`` (set :attr:`graph`, :attr:`world_key`, :attr:`driver`); returns its first
        frame."""

    def warmup_actions(self, result) -> Mapping[str, np.ndarray]:
        """The commands of one warm-up step (by action name), from that step's graph result."""
        raise NotImplementedError(f"{type(self).__name__} has warmup = {self.warmup} but no warmup_actions")

    @abstractmethod
    def observe(self, result):
        """The modulator's :class:`wtfg.modulator.ModulatorInput` at the step ``result``."""

    @abstractmethod
    def act(self, decision):
        """Apply ``decision`` at the current :attr:`result`; returns ``(next frame, rewards (N,), terminated,
        truncated, info)`` (the frame's graph step comes next)."""

    # -- the phases a vector env drives ---------------------------------------------------------

    def start(self, seed: int):
        """:meth:`begin` the episode and arm the warm-up; returns the frame to step."""
        frame = self.begin(seed)
        self._warm = self.warmup
        return frame

    def advance(self, result):
        """Take the graph's ``result`` on the pending frame: the next frame to step while warming up, else
        ``None`` (then :attr:`observation` is ready)."""
        if getattr(self, "_warm", 0) > 0:
            self._warm -= 1
            return self.driver.step(dict(self.warmup_actions(result)))
        self.result = result
        self.observation = self.observe(result)
        return None

    # -- alone, on the env's own GTSAM graph ----------------------------------------------------

    def reset(self, seed: int):
        frame = self.start(seed)
        self.graph.reset()
        return self._settle(frame)

    def step(self, decision):
        frame, reward, terminated, truncated, info = self.act(decision)
        return self._settle(frame), reward, terminated, truncated, info

    def _settle(self, frame):
        while frame is not None:
            frame = self.advance(self.graph.step(frame.measurements, frame.actions))
        return self.observation


class VectorModulatorEnv:
    """``batch`` envs from ``make_env`` (:class:`GraphModulatorEnv` s, or wrappers with the same phases, e.g.
    :class:`wtfg.supervised.ExpertBonus`), their graphs the copies of one batched graph per structure.

    Use: :meth:`start` an episode in a slot, :meth:`poll` for the slots whose observation is ready,
    :meth:`act` each of them; a slot whose episode has ended gets its final observation from the
    next :meth:`poll` and can then be started again.
    """

    def __init__(self, make_env: Callable[[], GraphModulatorEnv], batch: int):
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch is the number of environments, a positive integer; got {batch!r}")
        self.batch = batch
        self.envs = [make_env() for _ in range(batch)]
        missing = [m for m in ("start", "advance", "act") if not hasattr(self.envs[0], m)]
        if missing:
            raise TypeError(f"{type(self.envs[0]).__name__} cannot run in a VectorModulatorEnv: it has no "
                            f"{', '.join(missing)} (derive it from wtfg.rollouts.GraphModulatorEnv)")
        self._graphs: dict = {}
        self._pending: dict[int, object] = {}
        self._key: dict[int, Hashable] = {}

    def start(self, b: int, seed: int) -> None:
        """Start the episode of ``seed`` in slot ``b`` (its frames are stepped from the next :meth:`poll` on)."""
        from wtfg.batched import BatchedGraph

        if b in self._pending:
            raise RuntimeError(f"slot {b} has a frame waiting for its graph step: poll() before starting it again")
        env = self.envs[b]
        frame = env.start(seed)
        key = env.world_key if env.world_key is not None else id(env.graph)
        if key not in self._graphs:
            self._graphs[key] = BatchedGraph(env.graph, batch=self.batch)
        self._graphs[key].reset(envs=[b])
        self._key[b] = key
        self._pending[b] = frame

    def poll(self) -> dict[int, object]:
        """One round: step every waiting frame (one batched step per structure); returns slot → observation
        of the slots now ready to decide (the rest are warming up)."""
        ready = {}
        groups: dict = {}
        for b in self._pending:
            groups.setdefault(self._key[b], []).append(b)
        for key, idx in groups.items():
            idx.sort()
            out, _ = step_frames(self._graphs[key], [self._pending[b] for b in idx], idx)
            for j, b in enumerate(idx):
                nxt = self.envs[b].advance(out.copy(j))
                if nxt is None:
                    del self._pending[b]
                    ready[b] = self.envs[b].observation
                else:
                    self._pending[b] = nxt
        return ready

    def act(self, b: int, decision):
        """Apply slot ``b``'s ``decision`` (one team's); returns ``(rewards (N,), terminated, truncated, info)``."""
        if b in self._pending:
            raise RuntimeError(f"slot {b} is not ready to act: its frame waits for the next poll()")
        frame, reward, terminated, truncated, info = self.envs[b].act(decision)
        self._pending[b] = frame
        return reward, terminated, truncated, info

    def act_all(self, decisions: Mapping[int, object]) -> dict[int, tuple]:
        """:meth:`act` for every slot of ``decisions`` (slot → one team's decision); returns slot → its result."""
        return {b: self.act(b, d) for b, d in decisions.items()}

    def close(self) -> None:
        """Nothing to release (the envs live in this process)."""


class ProcessVectorEnv:
    """A :class:`VectorModulatorEnv` split over ``workers`` processes.

    The same interface (:meth:`start`, :meth:`poll`, :meth:`act_all`) and the same rollouts (each
    episode is the same whichever process plays it); the workers step their physics and their
    batched graphs in parallel while this process decides. An episode is placed by its graph
    structure where the env can tell it from the seed (:meth:`GraphModulatorEnv.world_key_for`):
    each structure has one worker (assigned in order of first appearance), so a round's batched
    steps are shared out between the workers instead of every worker stepping every structure with
    fewer copies; otherwise slot ``b`` plays in worker ``b mod W``. ``make_env`` must be picklable
    (a module-level function or class, or a ``functools.partial`` of one): the workers are spawned.
    """

    def __init__(self, make_env: Callable, batch: int, workers: int):
        import multiprocessing as mp

        if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= batch:
            raise ValueError(f"workers must be an integer in [1, batch = {batch}], got {workers!r}")
        self.batch, self.workers = batch, workers
        self._probe = make_env()  # tells an episode's structure from its seed
        ctx = mp.get_context("spawn")
        self._pipes, self._procs = [], []
        for w in range(workers):
            mine, theirs = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(theirs, make_env, batch, os.getpid(), _picklable_filters()),
                            daemon=True, name=f"wtfg-rollout-{w}")
            p.start()
            theirs.close()
            self._pipes.append(mine)
            self._procs.append(p)
        for w, pipe in enumerate(self._pipes):
            _answer(pipe, w)  # the worker built its envs (or says why it could not)
        self._starts: dict[int, list] = {w: [] for w in range(workers)}
        self._free = {w: list(range(batch))[::-1] for w in range(workers)}  # each worker can hold every slot
        self._where: dict[int, tuple[int, int]] = {}  # slot → (worker, its local slot)
        self._slot: dict[tuple[int, int], int] = {}
        self._owner: dict = {}  # structure → worker

    def start(self, b: int, seed: int) -> None:
        key = getattr(self._probe, "world_key_for", lambda s: None)(int(seed))
        if key is None:
            w = b % self.workers
        else:
            w = self._owner.setdefault(key, len(self._owner) % self.workers)
        if b in self._where:  # the slot's last episode has ended: free its place
            old = self._where.pop(b)
            del self._slot[old]
            self._free[old[0]].append(old[1])
        i = self._free[w].pop()
        self._where[b], self._slot[(w, i)] = (w, i), b
        self._starts[w].append((i, int(seed)))

    def poll(self) -> dict[int, object]:
        for w, pipe in enumerate(self._pipes):
            _send(pipe, ("poll", self._starts[w]))
            self._starts[w] = []
        ready = {}
        for w, pipe in enumerate(self._pipes):
            ready.update({self._slot[(w, i)]: obs for i, obs in _answer(pipe, w).items()})
        return ready

    def act_all(self, decisions: Mapping[int, object]) -> dict[int, tuple]:
        parts: dict[int, dict] = {w: {} for w in range(self.workers)}
        for b, d in decisions.items():
            w, i = self._where[b]
            parts[w][i] = d
        for w, pipe in enumerate(self._pipes):
            _send(pipe, ("act", parts[w]))
        out = {}
        for w, pipe in enumerate(self._pipes):
            out.update({self._slot[(w, i)]: r for i, r in _answer(pipe, w).items()})
        return out

    def close(self) -> None:
        for pipe in self._pipes:
            try:
                _send(pipe, ("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()

    def __del__(self):
        if getattr(self, "_procs", None):
            self.close()
            self._procs = []


def _send(pipe, message) -> None:
    """Plain pickle over the pipe: ``multiprocessing`` would hand torch tensors over as shared-memory file
    descriptors, which run out (``received 0 items of ancdata``) with many small tensors in flight."""
    pipe.send_bytes(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))


def _receive(pipe):
    return pickle.loads(pipe.recv_bytes())


def _answer(pipe, w: int):
    try:
        kind, value = _receive(pipe)
    except EOFError:
        raise RuntimeError(f"rollout worker {w} exited without answering (its traceback is above; a script that "
                           "starts workers needs `if __name__ == '__main__':`)") from None
    if kind == "error":
        raise RuntimeError(f"rollout worker {w} failed:\n{value}")
    return value


def _picklable_filters() -> list:
    """This process's warning filters, for the workers (a caller that silenced the gates' notes silences theirs)."""
    import pickle
    import warnings

    out = []
    for f in warnings.filters:
        try:
            pickle.dumps(f)
        except Exception:  # noqa: BLE001 - a filter that cannot travel stays behind
            continue
        out.append(f)
    return out


def _worker(pipe, make_env, batch: int, parent: int, filters=()) -> None:
    """A worker of :class:`ProcessVectorEnv`: its own vector env of ``batch`` slots, driven over ``pipe``."""
    import traceback
    import warnings

    from wtfg.threads import one_thread
    from wtfg.workers import exit_with_parent

    exit_with_parent(parent)
    one_thread()
    try:
        for action, message, category, module, lineno in reversed(list(filters)):  # the parent's, in its order
            warnings.filterwarnings(action, getattr(message, "pattern", message) or "", category,
                                    getattr(module, "pattern", module) or "", lineno)
        venv = VectorModulatorEnv(make_env, batch)
        _send(pipe, ("ok", None))
    except Exception:  # noqa: BLE001 - reported to the parent, which raises
        _send(pipe, ("error", traceback.format_exc()))
        return
    while True:
        cmd, payload = _receive(pipe)
        if cmd == "close":
            return
        try:
            if cmd == "poll":
                for b, seed in payload:
                    venv.start(b, seed)
                _send(pipe, ("ok", venv.poll()))
            elif cmd == "act":
                _send(pipe, ("ok", venv.act_all(payload)))
        except Exception:  # noqa: BLE001
            _send(pipe, ("error", traceback.format_exc()))
