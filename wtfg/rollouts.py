"""Vectorised rollouts of the task factor: ``B`` training environments, one batched graph, one policy call.

:class:`GraphModulatorEnv` is the base of the tasks' :class:`wtfg.ppo.ModulatorEnv` s whose
world factor is an AICON graph. A subclass says what happens *around* a graph step — start an
episode (:meth:`~GraphModulatorEnv.begin`), the warm-up commands, the modulator's view of a step
(:meth:`~GraphModulatorEnv.observe`), how a decision acts (:meth:`~GraphModulatorEnv.act`) —
and never steps the graph itself. Run alone (``reset``/``step``) the env steps its own GTSAM
graph; in a :class:`VectorModulatorEnv` the steps of ``B`` envs are one
:class:`wtfg.batched.BatchedGraph` step. One definition of the task's logic serves both. A task
may read a round's batched result for all its copies at once (:meth:`~GraphModulatorEnv.read_batch`,
search's features and commands); each env's copy of the result is split only when it is read
(:class:`LazyCopy`).

:class:`VectorModulatorEnv` advances in *rounds*: every env with a frame waiting (warming up, or
after its last decision) has it stepped in one batched graph step per graph structure; the envs
whose observation is then ready are returned to the caller, who decides for all of them in one
policy call and hands each decision back (:meth:`~VectorModulatorEnv.act`). Episodes of different
lengths and warm-ups overlap freely: a finished env starts its next episode in the next round.
:meth:`wtfg.ppo.PPO.collect` drives it (see there for why the rollout does not depend on ``B``).
"""

from __future__ import annotations

import copyreg
import io
import os
import pickle
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Hashable, Mapping

import numpy as np
import torch

from wtfg.vector import step_frames

__all__ = ["GraphModulatorEnv", "LazyCopy", "ProcessVectorEnv", "RayVectorEnv", "RolloutServer", "SplitVectorEnv",
           "VectorModulatorEnv"]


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

    def share_structure(self) -> bool:
        """Play every later episode on one graph structure, where the env can (its largest world, what an
        episode lacks never read; the same rollouts); returns whether it does. A vector env asks each of its
        envs (one batched step per round instead of one per structure)."""
        return False

    @property
    def unwrapped(self) -> GraphModulatorEnv:
        """The env itself (a wrapper such as :class:`wtfg.supervised.ExpertBonus` gives the env it wraps)."""
        return self

    @classmethod
    def read_batch(cls, envs: list[GraphModulatorEnv], result) -> None:
        """Before :meth:`advance`: read the batched step ``result`` (a :class:`wtfg.batched.BatchedStepResult`
        whose copy ``j`` is ``envs[j]``'s, all of this class) for every env at once. The default reads nothing:
        each env reads its own copy in :meth:`advance`. A task whose per-copy reading costs more than one pass
        over the batch overrides it (search: :meth:`wtfg.tasks.search.modulated.SearchModulatorEnv.read_batch`)."""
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


class LazyCopy:
    """Copy ``j`` of a batched step result (:meth:`wtfg.batched.BatchedStepResult.copy`), split only when first
    read: an env whose :meth:`GraphModulatorEnv.read_batch` read the batch may never need its own copy."""

    def __init__(self, batched, j: int):
        self._batched, self._j, self._copy = batched, j, None

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        if self._copy is None:
            self._copy = self._batched.copy(self._j)
        return getattr(self._copy, name)


class VectorModulatorEnv:
    """``batch`` envs from ``make_env`` (:class:`GraphModulatorEnv` s, or wrappers with the same phases, e.g.
    :class:`wtfg.supervised.ExpertBonus`), their graphs the copies of one batched graph per structure
    (``share``: one structure for all, where the envs can, :meth:`GraphModulatorEnv.share_structure`).

    Use: :meth:`start` an episode in a slot, :meth:`poll` for the slots whose observation is ready,
    :meth:`act` each of them; a slot whose episode has ended gets its final observation from the
    next :meth:`poll` and can then be started again.
    """

    def __init__(self, make_env: Callable[[], GraphModulatorEnv], batch: int, share: bool = True):
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch is the number of environments, a positive integer; got {batch!r}")
        self.batch = batch
        self.envs = [make_env() for _ in range(batch)]
        missing = [m for m in ("start", "advance", "act") if not hasattr(self.envs[0], m)]
        if missing:
            raise TypeError(f"{type(self.envs[0]).__name__} cannot run in a VectorModulatorEnv: it has no "
                            f"{', '.join(missing)} (derive it from wtfg.rollouts.GraphModulatorEnv)")
        if share:  # one structure for every episode where the envs can (GraphModulatorEnv.share_structure)
            for env in self.envs:
                getattr(env, "share_structure", lambda: False)()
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

    def abandon(self, b: int) -> None:
        """Drop slot ``b``'s episode in flight (its frame waiting, or its decision): the slot can be started again."""
        self._pending.pop(b, None)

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
            inner = [getattr(self.envs[b], "unwrapped", self.envs[b]) for b in idx]
            if all(type(e) is type(inner[0]) for e in inner) and hasattr(inner[0], "read_batch"):
                inner[0].read_batch(inner, out)
            for j, b in enumerate(idx):
                nxt = self.envs[b].advance(LazyCopy(out, j))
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


class SplitVectorEnv:
    """A :class:`VectorModulatorEnv` split over ``workers`` workers: the placement of episodes, which
    :class:`ProcessVectorEnv` (local processes) and :class:`RayVectorEnv` (Ray actors) share.

    The same interface (:meth:`start`, :meth:`poll`, :meth:`act_all`) and the same rollouts (each
    episode is the same whichever worker plays it); the workers step their physics and their
    batched graphs in parallel while this process decides. An episode is placed by its graph
    structure where the env can tell it from the seed (:meth:`GraphModulatorEnv.world_key_for`):
    each structure has one worker (assigned in order of first appearance), so a round's batched
    steps are shared out between the workers instead of every worker stepping every structure with
    fewer copies; otherwise slot ``b`` plays in worker ``b mod W``. ``make_env`` must be picklable
    (a module-level function or class, or a ``functools.partial`` of one).

    A subclass opens its workers (:meth:`_open`, each serving a :class:`RolloutServer`) and asks them
    (:meth:`_ask`: one request per worker, answered together).
    """

    def __init__(self, make_env: Callable, batch: int, workers: int, share: bool = True):
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch is the number of environments, a positive integer; got {batch!r}")
        if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= batch:
            raise ValueError(f"workers must be an integer in [1, batch = {batch}], got {workers!r}")
        self.batch, self.workers, self.share = batch, workers, share
        self._probe = make_env()  # tells an episode's structure from its seed
        if share:
            getattr(self._probe, "share_structure", lambda: False)()
        self._starts: dict[int, list] = {w: [] for w in range(workers)}
        self._free = {w: list(range(batch))[::-1] for w in range(workers)}  # each worker can hold every slot
        self._where: dict[int, tuple[int, int]] = {}  # slot → (worker, its local slot)
        self._slot: dict[tuple[int, int], int] = {}
        self._owner: dict = {}  # structure → worker
        self._open(make_env)

    def _open(self, make_env: Callable) -> None:
        raise NotImplementedError

    def _ask(self, requests: list[tuple[str, object]]) -> list:
        """Send ``requests[w]`` (a :meth:`RolloutServer.handle` command and its payload) to worker ``w``,
        all at once; returns their answers in worker order."""
        raise NotImplementedError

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

    def abandon(self, b: int) -> None:
        if b in self._where:
            w, i = self._where.pop(b)
            del self._slot[(w, i)]
            self._free[w].append(i)
            self._starts[w].append((i, None))  # the worker drops it before its next round

    def poll(self) -> dict[int, object]:
        answers = self._ask([("poll", self._starts[w]) for w in range(self.workers)])
        self._starts = {w: [] for w in range(self.workers)}
        return {self._slot[(w, i)]: obs for w, got in enumerate(answers) for i, obs in got.items()}

    def act_all(self, decisions: Mapping[int, object]) -> dict[int, tuple]:
        parts: list[dict] = [{} for _ in range(self.workers)]
        for b, d in decisions.items():
            w, i = self._where[b]
            parts[w][i] = d
        answers = self._ask([("act", part) for part in parts])
        return {self._slot[(w, i)]: r for w, got in enumerate(answers) for i, r in got.items()}

    def close(self) -> None:
        """Release the workers."""


class RolloutServer:
    """What a worker of a :class:`SplitVectorEnv` runs: its own :class:`VectorModulatorEnv` of ``batch``
    slots, on one thread, with the parent's warning ``filters`` (a caller that silenced the gates'
    notes silences theirs)."""

    def __init__(self, make_env: Callable, batch: int, filters=(), share: bool = True):
        from wtfg.threads import one_thread

        one_thread()
        for action, message, category, module, lineno in reversed(list(filters)):  # the parent's, in its order
            warnings.filterwarnings(action, getattr(message, "pattern", message) or "", category,
                                    getattr(module, "pattern", module) or "", lineno)
        self.venv = VectorModulatorEnv(make_env, batch, share)

    def handle(self, cmd: str, payload):
        """``("poll", [(slot, seed), ...])``: start those episodes (seed ``None``: abandon the slot's), then one round;
        ``("act", {slot: decision})``."""
        if cmd == "poll":
            for b, seed in payload:
                if seed is None:
                    self.venv.abandon(b)
                else:
                    self.venv.start(b, seed)
            return self.venv.poll()
        if cmd == "act":
            return self.venv.act_all(payload)
        raise ValueError(f"unknown rollout command {cmd!r}")


class ProcessVectorEnv(SplitVectorEnv):
    """A :class:`SplitVectorEnv` over ``workers`` spawned processes of this machine, which end with it."""

    def _open(self, make_env: Callable) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._pipes, self._procs = [], []
        for w in range(self.workers):
            mine, theirs = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(theirs, make_env, self.batch, os.getpid(), _picklable_filters(),
                                                            self.share),
                            daemon=True, name=f"wtfg-rollout-{w}")
            p.start()
            theirs.close()
            self._pipes.append(mine)
            self._procs.append(p)
        for w, pipe in enumerate(self._pipes):
            _answer(pipe, w)  # the worker built its envs (or says why it could not)

    def _ask(self, requests: list[tuple[str, object]]) -> list:
        for pipe, request in zip(self._pipes, requests):
            _send(pipe, request)
        return [_answer(pipe, w) for w, pipe in enumerate(self._pipes)]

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


class RayVectorEnv(SplitVectorEnv):
    """A :class:`SplitVectorEnv` over ``workers`` Ray actors (one CPU each) on the cluster at ``address``
    (default ``$RAY_ADDRESS``; this wtfg is shipped to its nodes), or on a local Ray instance of
    ``workers`` CPUs (:func:`wtfg.cluster.ray_session`). The rollouts are the same as in one process."""

    def __init__(self, make_env: Callable, batch: int, workers: int, address: str | None = None,
                 share: bool = True):
        self._address = address
        super().__init__(make_env, batch, workers, share)

    def _open(self, make_env: Callable) -> None:
        import contextlib

        from wtfg.cluster import ray_session

        self._session = contextlib.ExitStack()
        ray = self._ray = self._session.enter_context(ray_session(self._address, cpus=self.workers))
        server = ray.remote(num_cpus=1)(RolloutServer)
        self._actors = [server.remote(make_env, self.batch, _picklable_filters(), self.share)
                        for _ in range(self.workers)]
        self._ask([("poll", [])] * self.workers)  # the actors built their envs (or say why they could not)

    def _ask(self, requests: list[tuple[str, object]]) -> list:
        refs = [actor.handle.remote(*request) for actor, request in zip(self._actors, requests)]
        try:
            return self._ray.get(refs)
        except self._ray.exceptions.RayError as err:
            raise RuntimeError(f"a rollout actor failed:\n{err}") from None

    def close(self) -> None:
        actors, self._actors = getattr(self, "_actors", []), []
        for actor in actors:
            self._ray.kill(actor)
        if getattr(self, "_session", None) is not None:
            self._session.close()
            self._session = None


def _tensor_as_array(t: torch.Tensor):
    """Pickle a plain CPU tensor as its numpy array (torch's own reduction costs ~10x more per small tensor)."""
    if t.requires_grad or t.device.type != "cpu" or t.layout != torch.strided or t.is_conj() or t.is_neg() \
            or t.dtype in (torch.bfloat16,) or t.is_quantized:
        return t.__reduce_ex__(pickle.HIGHEST_PROTOCOL)
    return torch.from_numpy, (t.numpy(),)


def _send(pipe, message) -> None:
    """Plain pickle over the pipe: ``multiprocessing`` would hand torch tensors over as shared-memory file
    descriptors, which run out (``received 0 items of ancdata``) with many small tensors in flight; tensors
    travel as numpy arrays (:func:`_tensor_as_array`)."""
    buffer = io.BytesIO()
    pickler = pickle.Pickler(buffer, protocol=pickle.HIGHEST_PROTOCOL)
    pickler.dispatch_table = {**copyreg.dispatch_table, torch.Tensor: _tensor_as_array}
    pickler.dump(message)
    pipe.send_bytes(buffer.getbuffer())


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
    """This process's warning filters, for the workers."""
    out = []
    for f in warnings.filters:
        try:
            pickle.dumps(f)
        except Exception:  # noqa: BLE001 - a filter that cannot travel stays behind
            continue
        out.append(f)
    return out


def _worker(pipe, make_env, batch: int, parent: int, filters=(), share: bool = True) -> None:
    """A process of :class:`ProcessVectorEnv`: a :class:`RolloutServer` driven over ``pipe``."""
    import traceback

    from wtfg.workers import exit_with_parent

    exit_with_parent(parent)
    try:
        server = RolloutServer(make_env, batch, filters, share)
        _send(pipe, ("ok", None))
    except Exception:  # noqa: BLE001 - reported to the parent, which raises
        _send(pipe, ("error", traceback.format_exc()))
        return
    while True:
        cmd, payload = _receive(pipe)
        if cmd == "close":
            return
        try:
            _send(pipe, ("ok", server.handle(cmd, payload)))
        except Exception:  # noqa: BLE001
            _send(pipe, ("error", traceback.format_exc()))
