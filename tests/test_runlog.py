"""Run logs: roundtrip, Foxglove-readable encodings, and logs of interrupted runs."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from wtfg import runlog
from wtfg.runlog import RunLogReader, RunLogWriter


def _write_example(path: Path) -> None:
    with RunLogWriter(path, metadata={"task": "pendulum", "seed": "7"}, dt=0.1) as log:
        for k in range(3):
            log.write("/beliefs/pose", k, {"mean": np.array([k, 2.0 * k]), "cov": torch.eye(2) * (k + 1)})
            log.write("/goals/reach", k, {"cost": np.float32(0.5 * k), "available": np.bool_(k > 0)})
            log.end_step()
        log.write("/paths/push", 3, {"paths": [{"goal": "reach", "trace": [1.0, 2.0], "gradient": [[0.0]]}]})


def test_roundtrip_messages_metadata_and_schemas(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_example(path)
    reader = RunLogReader(path)
    assert reader.complete
    assert reader.metadata == {"task": "pendulum", "seed": "7"}
    assert reader.topics() == ["/beliefs/pose", "/goals/reach", "/paths/push"]
    messages = list(reader.messages())
    assert [(t, s) for t, s, _ in messages] == [
        ("/beliefs/pose", 0), ("/goals/reach", 0), ("/beliefs/pose", 1), ("/goals/reach", 1),
        ("/beliefs/pose", 2), ("/goals/reach", 2), ("/paths/push", 3)]
    assert messages[2][2] == {"step": 1, "mean": [1.0, 2.0], "cov": [[2.0, 0.0], [0.0, 2.0]]}
    assert messages[3][2] == {"step": 1, "cost": 0.5, "available": True}
    assert list(reader.messages(prefix="/goals/")) == [m for m in messages if m[0] == "/goals/reach"]
    assert [m[0] for m in reader.messages(topics=["/paths/push"])] == ["/paths/push"]

    beliefs = reader.schema("/beliefs/pose")["properties"]
    assert beliefs["mean"] == {"type": "array", "items": {"type": "number"}}
    assert beliefs["cov"]["items"] == {"type": "array", "items": {"type": "number"}}
    assert reader.schema("/goals/reach")["properties"]["available"] == {"type": "boolean"}
    path_item = reader.schema("/paths/push")["properties"]["paths"]["items"]
    assert path_item["type"] == "object"
    assert set(path_item["properties"]) == {"goal", "trace", "gradient"}
    assert path_item["properties"]["goal"] == {"type": "string"}


def test_encodings_and_log_times_seen_by_mcap(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_example(path)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes  # indexed: Foxglove can seek
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
            step = json.loads(message.data)["step"]
            assert message.log_time == round(step * 0.1 * 1e9)
        assert [m.name for m in reader.iter_metadata()] == ["wtfg"]


def test_explicit_schema_is_stored_and_must_not_change(tmp_path: Path) -> None:
    schema = {"type": "object", "properties": {"step": {"type": "integer"}, "x": {"type": "number"}}}
    with RunLogWriter(tmp_path / "run.mcap") as log:
        log.write("/policy/pi", 0, {"x": 1.0}, schema=schema)
        log.write("/policy/pi", 1, {"x": 2.0}, schema=schema)
        with pytest.raises(ValueError, match="schema differs"):
            log.write("/policy/pi", 2, {"x": 3.0}, schema={"type": "object"})
    assert RunLogReader(tmp_path / "run.mcap").schema("/policy/pi") == schema


def test_nonfinite_values_become_null_with_one_warning_per_topic(tmp_path: Path) -> None:
    with RunLogWriter(tmp_path / "run.mcap") as log:
        with pytest.warns(UserWarning, match="/beliefs/b.*null") as caught:
            log.write("/beliefs/b", 0, {"mean": np.array([np.nan, 1.0]), "cov": [[np.inf]]})
            log.write("/beliefs/b", 1, {"mean": np.array([np.nan, 1.0]), "cov": [[1.0]]})
        assert len(caught) == 1
    (_, _, message), _ = RunLogReader(tmp_path / "run.mcap").messages()
    assert message == {"step": 0, "mean": [None, 1.0], "cov": [[None]]}


def test_bad_values_are_refused(tmp_path: Path) -> None:
    with RunLogWriter(tmp_path / "run.mcap") as log:
        with pytest.raises(TypeError, match=r"/x message\['z'\]"):
            log.write("/x", 0, {"z": object()})
        with pytest.raises(ValueError, match="non-negative"):
            log.write("/x", -1, {"z": 1.0})
    with pytest.raises(TypeError, match="str to str"):
        RunLogWriter(tmp_path / "other.mcap", metadata={"seed": 3})


def test_close_is_idempotent_and_runs_on_interrupt(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with pytest.raises(KeyboardInterrupt):
        with RunLogWriter(path) as log:
            log.write("/sensors/s", 0, {"value": [1.0]})
            raise KeyboardInterrupt
    log.close()
    with pytest.raises(ValueError, match="closed"):
        log.write("/sensors/s", 1, {"value": [1.0]})
    reader = RunLogReader(path)
    assert reader.complete and [s for _, s, _ in reader.messages()] == [0]


KILLED_WRITER = textwrap.dedent("""
    import importlib.util, os, signal, sys
    import numpy as np
    # Load wtfg/runlog.py alone (it imports nothing else from wtfg): a fast start.
    spec = importlib.util.spec_from_file_location("runlog", sys.argv[3])
    runlog = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(runlog)
    log = runlog.RunLogWriter(sys.argv[1], metadata={"run": "killed"})
    for k in range(int(sys.argv[2])):
        log.write("/sensors/gps", k, {"value": np.full(2, float(k))})
        log.write("/beliefs/pose", k, {"mean": [float(k)], "cov": [[1.0]]})
        log.end_step()
    log.write("/sensors/gps", 999, {"value": [0.0, 0.0]})  # after the last end_step: may be lost
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_log_of_a_killed_run_keeps_every_ended_step(tmp_path: Path) -> None:
    path, steps = tmp_path / "killed.mcap", 40
    proc = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(path), str(steps), runlog.__file__],
                          capture_output=True, timeout=60)
    assert proc.returncode == -9, proc.stderr.decode()
    assert not path.exists()  # an unfinished log never bears the finished name
    partial = Path(str(path) + ".part")
    with pytest.warns(UserWarning, match="not closed"):
        reader = RunLogReader(partial)
    assert not reader.complete
    assert reader.metadata == {"run": "killed"}
    assert reader.topics() == ["/beliefs/pose", "/sensors/gps"]
    gps = [(step, m["value"]) for _, step, m in reader.messages(topics=["/sensors/gps"])]
    assert gps == [(k, [float(k)] * 2) for k in range(steps)]
    assert [s for _, s, _ in reader.messages(prefix="/beliefs/")] == list(range(steps))


def test_the_stock_mcap_reader_opens_a_recovered_log_with_every_ended_step(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path, steps = tmp_path / "killed.mcap", 25
    proc = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(path), str(steps), runlog.__file__],
                          capture_output=True, timeout=60)
    assert proc.returncode == -9, proc.stderr.decode()
    partial = str(path) + ".part"
    from mcap.exceptions import McapError

    with open(partial, "rb") as f, pytest.raises(McapError):  # what the issue found: the stock reader gives up
        list(make_reader(f).iter_messages())
    out, kept = runlog.recover(partial)
    assert out == str(path) and kept == 2 * steps
    with open(out, "rb") as f:
        reader = make_reader(f)
        got = [(c.topic, json.loads(m.data)["step"]) for _, c, m in reader.iter_messages(topics=["/sensors/gps"])]
        assert reader.get_summary().statistics.message_count == 2 * steps
    assert got == [("/sensors/gps", k) for k in range(steps)]
    again = RunLogReader(out)  # finished: no warning, the same messages, metadata and schemas
    assert again.complete and again.metadata == {"run": "killed"}
    assert again.schema("/sensors/gps") == RunLogReader(out).schema("/sensors/gps")
    with pytest.raises(ValueError, match="pass an output other than"):
        runlog.recover(out, out)


def test_truncated_log_yields_a_prefix_and_stops_cleanly(tmp_path: Path) -> None:
    full_path = tmp_path / "full.mcap"
    with RunLogWriter(full_path) as log:
        for k in range(6):
            log.write("/sensors/s", k, {"value": [float(k)] * 4})
            log.end_step()
    full = list(RunLogReader(full_path).messages())
    data = full_path.read_bytes()
    recovered = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for cut in range(0, len(data), 11):
            cut_path = tmp_path / "cut.mcap"
            cut_path.write_bytes(data[:max(cut, 8)])
            reader = RunLogReader(cut_path)
            messages = list(reader.messages())
            assert not reader.complete
            assert messages == full[:len(messages)], f"cut at byte {cut}"
            recovered.append(len(messages))
    assert recovered == sorted(recovered) and recovered[0] == 0 and recovered[-1] == len(full)


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP1\r\n" + bytes(40)])
def test_non_mcap_file_is_a_clear_error(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "notes.mcap"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=rf"{path.name} is not an MCAP file"):
        RunLogReader(path)
