"""Faults during a run, in process with the small stand-ins: damaged checkpoints, unfinished
saves, the code version, the work directory lock, unreadable frames and non-finite steps."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from _train_fixtures import RandomPairs, TinyNet, tiny_loss
from hrjax.config import Config, DataConfig, TrainConfig
from hrjax.data.pipeline import BatchIterator
from hrjax.errors import HrjaxError
from hrjax.train.checkpoint import DAMAGED_DIR, Checkpointer, code_version, code_version_warning
from hrjax.train.loop import train
from hrjax.train.state import abstract_train_state
from hrjax.train.workdir_lock import LOCK_FILE, hold_workdir, read_holder

BATCH = 4


def tiny_config(num_steps: int, max_skipped: int = 10, **train_fields) -> Config:
    fields = dict(batch_size=BATCH, num_steps=num_steps, log_every=1, checkpoint_every=2, keep_checkpoints=5)
    fields.update(train_fields)
    return Config(train=TrainConfig(**fields), data=DataConfig(max_skipped=max_skipped))


def run(config, workdir, source=None, **kwargs):
    return train(config, workdir, loss_fn=tiny_loss, model_fn=TinyNet, source=source or RandomPairs(),
                 progress=False, **kwargs)


def arrays(state) -> dict[str, np.ndarray]:
    import jax

    from hrjax.train.checkpoint import flatten_state

    return {k: np.asarray(v) for k, v in flatten_state(jax.device_get(state)).items()}


def assert_bit_identical(a, b):
    la, lb = arrays(a), arrays(b)
    assert la.keys() == lb.keys()
    assert not [k for k in la if not np.array_equal(la[k], lb[k])]


def metrics(workdir) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def truncate(path, keep: int = 20) -> None:
    path.write_bytes(path.read_bytes()[:keep])


# --- checkpoints -----------------------------------------------------------------------------

@pytest.mark.parametrize("asynchronous", [False, True])
def test_synchronous_checkpoints_are_finished_when_the_next_step_starts(tmp_path, monkeypatch, asynchronous):
    """train.async_checkpoints=false: every save is on disk, finished, before the loop goes on
    (a kill then loses at most checkpoint_every steps); asynchronous saves are not waited for."""
    finished_after_save = []
    save = Checkpointer.save

    def watched(self, state, **kwargs):
        saved = save(self, state, **kwargs)
        step = int(state.step)
        finished_after_save.append((self.directory / str(step) / "_CHECKPOINT_METADATA").exists())
        return saved

    monkeypatch.setattr(Checkpointer, "save", watched)
    if asynchronous:  # the async write then cannot finish before save() returns
        import orbax.checkpoint as ocp

        finalize = ocp.CheckpointManager._finalize
        monkeypatch.setattr(ocp.CheckpointManager, "_finalize",
                            lambda *a, **kw: (time.sleep(0.5), finalize(*a, **kw))[1])
    run(tiny_config(4, async_checkpoints=asynchronous), tmp_path / "run")
    assert len(finished_after_save) == 2  # steps 2 and 4
    assert finished_after_save == [not asynchronous] * 2
    with Checkpointer(tmp_path / "run") as checkpointer:
        assert checkpointer.all_steps() == [2, 4]


def test_a_damaged_newest_checkpoint_resumes_from_the_next_older(tmp_path, capsys):
    straight = run(tiny_config(6), tmp_path / "straight")
    run(tiny_config(4), tmp_path / "run")  # checkpoints 2, 4
    truncate(tmp_path / "run" / "checkpoints" / "4" / "meta" / "metadata")
    capsys.readouterr()
    resumed = run(tiny_config(6), tmp_path / "run")
    err = capsys.readouterr().err
    notes = [line for line in err.splitlines() if "does not restore" in line]
    assert len(notes) == 1 and "checkpoint 4 does not restore" in notes[0] and "JSONDecodeError" in notes[0]
    assert resumed.resumed_from == 2 and resumed.step == 6
    assert_bit_identical(resumed.state, straight.state)
    # the damaged one is kept aside, and step 4 was saved again in its place
    assert (tmp_path / "run" / DAMAGED_DIR / "4" / "meta").is_dir()
    with Checkpointer(tmp_path / "run") as checkpointer:
        assert checkpointer.all_steps() == [2, 4, 6]
    assert [line["step"] for line in metrics(tmp_path / "run")] == list(range(1, 7))


def test_a_missing_array_file_falls_back_and_none_restoring_lists_what_was_tried(tmp_path, capsys):
    run(tiny_config(4), tmp_path)
    for path in (tmp_path / "checkpoints" / "4" / "state").rglob("manifest.ocdbt"):
        path.unlink()
    config = tiny_config(4)
    _, template = abstract_train_state(config, model_fn=TinyNet)
    with Checkpointer(tmp_path) as checkpointer:
        _, meta = checkpointer.restore_newest(template, config)
        assert meta["step"] == 2
        assert checkpointer.all_steps() == [2]
    assert "checkpoint 4 does not restore" in capsys.readouterr().err
    truncate(tmp_path / "checkpoints" / "2" / "meta" / "metadata")
    with Checkpointer(tmp_path) as checkpointer:
        with pytest.raises(HrjaxError) as info:
            checkpointer.restore_newest(template, config, log=lambda line: None)
    message = str(info.value)
    assert "no checkpoint restores (tried 2 (" in message and str(tmp_path) in message and "\n" not in message


def test_a_checkpoint_of_another_model_is_not_skipped_as_damage(tmp_path):
    import jax.numpy as jnp
    from flax import nnx

    class WiderNet(TinyNet):
        def __init__(self, *, axis_name="data", seed=0):
            super().__init__(axis_name=axis_name, seed=seed)
            self.extra = nnx.Param(jnp.zeros((3,), jnp.float32))

    run(tiny_config(4), tmp_path)
    config = tiny_config(4)
    _, template = abstract_train_state(config, model_fn=WiderNet)
    with Checkpointer(tmp_path) as checkpointer:
        with pytest.raises(HrjaxError, match="checkpoint 4 does not match the config"):
            checkpointer.restore_newest(template, config, log=lambda line: pytest.fail(line))
        assert checkpointer.all_steps() == [2, 4]


def test_unfinished_saves_are_removed_and_the_kept_count_holds(tmp_path, capsys):
    run(tiny_config(4, keep_checkpoints=2), tmp_path)
    unfinished = tmp_path / "checkpoints" / "6.orbax-checkpoint-tmp-1766250000000"
    unfinished.mkdir()
    (unfinished / "state").mkdir()
    with Checkpointer(tmp_path) as reader:  # e.g. hrjax predict beside a live trainer: hands off
        assert reader.all_steps() == [2, 4]
    assert unfinished.is_dir()
    capsys.readouterr()
    run(tiny_config(8, keep_checkpoints=2), tmp_path)
    assert "removed 1 unfinished save(s)" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["6", "8"]


def test_a_checkpoint_records_the_code_version_and_a_resume_under_another_says_so(tmp_path, capsys):
    run(tiny_config(2), tmp_path)
    with Checkpointer(tmp_path) as checkpointer:
        meta = checkpointer.read_meta()
    assert meta["code_version"] == code_version() and meta["code_version"]["hrjax"]
    assert code_version_warning(meta) is None
    path = tmp_path / "checkpoints" / "2" / "meta" / "metadata"
    stored = json.loads(path.read_text())
    stored["code_version"] = {"hrjax": "0.0.1", "git": "0123456789abcdef"}
    path.write_text(json.dumps(stored))
    capsys.readouterr()
    result = run(tiny_config(3), tmp_path)
    assert result.resumed_from == 2
    warnings = [line for line in capsys.readouterr().err.splitlines() if "WARNING" in line]
    assert len(warnings) == 1
    assert "written by hrjax 0.0.1 (git 0123456789ab)" in warnings[0]


# --- one writer per work directory -----------------------------------------------------------

HOLDER = ("import sys, time\nfrom hrjax.train.workdir_lock import hold_workdir\n"
          "with hold_workdir(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(600)\n")


@pytest.fixture
def other_holder(tmp_path):
    """A live process holding tmp_path/run's lock."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path / "run")], stdout=subprocess.PIPE,
                            text=True, env=env)
    assert proc.stdout.readline().strip() == "held"
    yield proc
    proc.kill()
    proc.wait()


def test_a_second_trainer_is_refused_naming_the_holder(tmp_path, other_holder, capsys):
    with pytest.raises(HrjaxError) as info:
        run(tiny_config(2), tmp_path / "run")
    message = str(info.value)
    assert f"pid {other_holder.pid} on host {socket.gethostname()}" in message and "\n" not in message
    assert not (tmp_path / "run" / "checkpoints").exists()
    from hrjax.cli import main

    assert main(["train", "--config", "cpu_test", "--workdir", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hrjax train: error: work directory") and f"pid {other_holder.pid}" in err
    assert "\n" not in err
    assert main(["demo", "--workdir", str(tmp_path / "run"), "--no-progress"]) == 2  # before rendering
    err = capsys.readouterr().err.strip()
    assert err.startswith("hrjax demo: error: work directory") and f"pid {other_holder.pid}" in err
    assert not (tmp_path / "run" / "synthetic").exists()


def test_a_stale_lock_is_taken_over_with_a_note(tmp_path):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    workdir = tmp_path / "run"
    workdir.mkdir()
    record = {"pid": gone.pid, "host": socket.gethostname(), "command": "hrjax train", "started": "earlier"}
    (workdir / LOCK_FILE).write_text(json.dumps(record))
    notes = []
    with hold_workdir(workdir, note=notes.append) as path:
        assert read_holder(path)["pid"] == os.getpid()
        with hold_workdir(workdir, note=notes.append):  # re-entrant: hrjax demo around train
            pass
        assert read_holder(path)["pid"] == os.getpid()
    assert len(notes) == 1 and f"from pid {gone.pid}" in notes[0] and "is gone" in notes[0]
    assert read_holder(workdir / LOCK_FILE) == {}  # released: an empty file takes no note
    with hold_workdir(workdir, note=notes.append):
        pass
    assert len(notes) == 1


def test_a_lock_of_another_host_is_refused_with_the_file_to_delete(tmp_path):
    record = {"pid": 1, "host": "elsewhere.example", "command": "hrjax train", "started": "earlier"}
    (tmp_path / LOCK_FILE).write_text(json.dumps(record))
    with pytest.raises(HrjaxError, match=f"host elsewhere.example .*delete {tmp_path / LOCK_FILE}"):
        with hold_workdir(tmp_path):
            pass


# --- unreadable frames -----------------------------------------------------------------------

class CodedSource:
    """Example i carries i in every pixel; ``bad`` indices raise like an unreadable frame."""

    def __init__(self, size, bad=()):
        self.size, self.bad = size, set(bad)

    def __len__(self):
        return self.size

    def load(self, index, flip=False):
        if index in self.bad:
            raise HrjaxError(f"cannot decode image (corrupt or not an image): frame_{index}.png")
        image = np.full((2, 3, 3), index, np.float32)
        return {"target": image, "reference": image, "K": np.eye(3, dtype=np.float32)}


def stream(iterator, count) -> list[int]:
    return [int(v) for _ in range(count) for v in next(iterator)["target"][:, 0, 0, 0]]


def test_an_unreadable_example_is_replaced_by_the_next_index_and_counted_once():
    from hrjax.data.pipeline import BatchIterator

    warnings = []
    with BatchIterator(CodedSource(6), 3, seed=1, flip=False) as clean:
        expected = stream(clean, 6)  # three epochs
    with BatchIterator(CodedSource(6, bad={2}), 3, seed=1, flip=False, max_skipped=3, warn=warnings.append) as it:
        got = stream(it, 6)
        assert it.skipped == 1 and list(it.unreadable) == [2]
    assert got == [3 if i == 2 else i for i in expected]
    assert len(warnings) == 1 and "frame_2.png" in warnings[0]
    # a resume handed the unreadable ones gives the same stream without reading them again
    with BatchIterator(CodedSource(6, bad={2}), 3, seed=1, flip=False, position=2, max_skipped=3,
                       known_unreadable=[(2, "frame_2.png")], warn=warnings.append) as resumed:
        assert stream(resumed, 4) == got[6:] and resumed.skipped == 1
    assert len(warnings) == 1


def test_more_unreadable_examples_than_allowed_stop_with_one_line():
    from hrjax.data.pipeline import BatchIterator

    with BatchIterator(CodedSource(6, bad={1, 2, 4}), 3, seed=0, max_skipped=2, warn=lambda line: None) as it:
        with pytest.raises(HrjaxError) as info:
            stream(it, 4)
    message = str(info.value)
    assert "more than data.max_skipped=2 unreadable examples (3" in message and ".png" in message
    assert "\n" not in message


class ThreadHosts:
    """Two hosts' BatchIterators in two threads with ``distributed.unreadable_exchange``, its
    all-gather replaced by a barrier over shared slots."""

    def __init__(self, source, batch_size, seed, max_skipped, capacity):
        from hrjax.train.distributed import unreadable_exchange

        self.barrier = threading.Barrier(2)
        self.slots = np.full((2, capacity), -1, np.int32)
        self.iterators = []
        for host in range(2):
            def allgather(mine, host=host):
                self.barrier.wait()
                self.slots[host] = mine
                self.barrier.wait()
                gathered = self.slots.copy()
                self.barrier.wait()
                return gathered

            self.iterators.append(BatchIterator(source, batch_size, seed=seed, flip=False, shard=(host, 2),
                                                max_skipped=max_skipped, warn=lambda line: None,
                                                exchange=unreadable_exchange(capacity, allgather)))

    def run(self, batches):
        """{host: [(skipped after each batch) ..., or the error that stopped it]}"""
        out = {0: [], 1: []}

        def host_loop(host):
            try:
                for _ in range(batches):
                    next(self.iterators[host])
                    out[host].append(self.iterators[host].skipped)
            except HrjaxError as err:
                out[host].append(err)
            finally:
                self.iterators[host].close()

        threads = [threading.Thread(target=host_loop, args=(h,)) for h in (0, 1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert not any(t.is_alive() for t in threads), "a host was left waiting in the exchange"
        return out


def test_several_hosts_count_and_stop_on_the_union_of_their_unreadable_examples():
    """Each host meets its own unreadable examples; the count is the run's on every host, and the
    budget stops both at the same batch although neither alone exceeds it."""
    bad = {1, 4, 6}  # seed 0: each host meets two of them in four batches
    single = BatchIterator(CodedSource(8, bad=bad), 4, seed=0, flip=False, max_skipped=10, warn=lambda line: None)
    expected = []
    with single:
        for _ in range(4):
            next(single)
            expected.append(single.skipped)
    alone = []  # each host's own count, without the exchange: short of the run's
    for host in (0, 1):
        with BatchIterator(CodedSource(8, bad=bad), 4, seed=0, flip=False, shard=(host, 2), max_skipped=10,
                           warn=lambda line: None) as it:
            for _ in range(4):
                next(it)
            alone.append(it.skipped)
    assert expected[-1] == len(bad) and max(alone) < len(bad), (expected, alone)
    counts = ThreadHosts(CodedSource(8, bad=bad), 4, seed=0, max_skipped=10, capacity=11).run(4)
    assert counts[0] == counts[1] == expected

    stopped = ThreadHosts(CodedSource(8, bad=bad), 4, seed=0, max_skipped=2, capacity=3).run(4)
    assert isinstance(stopped[0][-1], HrjaxError) and isinstance(stopped[1][-1], HrjaxError)
    assert len(stopped[0]) == len(stopped[1])  # the same batch
    assert "more than data.max_skipped=2 unreadable examples (3" in str(stopped[0][-1])


def test_merge_unreadable_keeps_this_hosts_reasons_and_adds_the_others():
    from hrjax.train.distributed import FOUND_BY_ANOTHER_HOST, merge_unreadable

    merged = merge_unreadable({5: "frame_5.png"}, np.array([[5, -1, -1], [2, 7, -1]]))
    assert merged == {5: "frame_5.png", 2: FOUND_BY_ANOTHER_HOST, 7: FOUND_BY_ANOTHER_HOST}
    assert merge_unreadable({}, np.full((2, 3), -1)) == {}


def test_hosts_meet_at_a_barrier_with_its_name_and_a_long_timeout():
    """Several hosts meet at the coordination service's barrier (gloo's first collective allows
    them 30 s apart); a host the others never join gets an error naming the barrier."""
    from hrjax.train.distributed import HOSTS_MEET_TIMEOUT_S, wait_for_hosts

    calls = []
    wait_for_hosts("hrjax/step-compiled@0", barrier=lambda **kw: calls.append(kw))
    assert calls == [{"key": "hrjax/step-compiled@0", "timeout_ms": HOSTS_MEET_TIMEOUT_S * 1000}]
    assert HOSTS_MEET_TIMEOUT_S >= 600  # a cold paper-scale compile on a CPU, not gloo's 30 s

    def never_joined(**kw):
        raise RuntimeError("DEADLINE_EXCEEDED: Barrier timed out")

    with pytest.raises(HrjaxError) as info:
        wait_for_hosts("hrjax/first-batch@5", 2.0, barrier=never_joined)
    assert "'hrjax/first-batch@5'" in str(info.value) and "waited 2 s" in str(info.value)
    assert "DEADLINE_EXCEEDED" in str(info.value)
    wait_for_hosts("hrjax/alone@0")  # one process, no distributed client: nothing to wait for


def test_training_skips_unreadable_frames_and_resumes_bit_identically(tmp_path, capsys):
    from hrjax.data.pipeline import BatchIterator

    order = BatchIterator(RandomPairs(), BATCH, seed=0)
    bad = {order.examples(1)[2][0], order.examples(8)[0][0]}  # met before and after the resume
    source = RandomPairs(poison=bad, exception=HrjaxError)
    straight = run(tiny_config(12), tmp_path / "straight", source)  # 48 examples of 64: most are met
    run(tiny_config(6), tmp_path / "run", source)
    resumed = run(tiny_config(12), tmp_path / "run", source)
    assert_bit_identical(resumed.state, straight.state)
    lines, straight_lines = metrics(tmp_path / "run"), metrics(tmp_path / "straight")
    assert [m["data/skipped"] for m in lines] == [m["data/skipped"] for m in straight_lines]
    assert lines[-1]["data/skipped"] == len(bad) and lines[0]["data/skipped"] <= lines[-1]["data/skipped"]
    err = capsys.readouterr().err
    assert all(f"poisoned example {i}" in err for i in bad)


def test_unreadable_frames_beyond_data_max_skipped_stop_the_run(tmp_path):
    source = RandomPairs(poison=set(range(0, 64, 4)), exception=HrjaxError)
    with pytest.raises(HrjaxError, match="more than data.max_skipped=1 unreadable"):
        run(tiny_config(12, max_skipped=1), tmp_path, source)


# --- non-finite steps ------------------------------------------------------------------------

class NaNPairs(RandomPairs):
    """RandomPairs whose ``nan`` examples have NaN pixels."""

    def __init__(self, nan, **kwargs):
        super().__init__(**kwargs)
        self.nan = set(nan)

    def load(self, index, flip=False):
        example = super().load(index, flip)
        if index in self.nan:
            example["target"] = np.full_like(example["target"], np.nan)
        return example


def test_a_nan_batch_is_skipped_and_counted(tmp_path):
    from hrjax.data.pipeline import BatchIterator

    nan_batch = 3  # the batch of step 4
    nan = {i for i, _ in BatchIterator(RandomPairs(), BATCH, seed=0).examples(nan_batch)[:1]}
    run(tiny_config(6), tmp_path, NaNPairs(nan))
    lines = metrics(tmp_path)
    assert [m["train/skipped_steps"] for m in lines] == [0, 0, 0, 1, 1, 1]
    assert all(np.isfinite(m["grad_norm"]) for m in lines if m["step"] != 4)


def test_non_finite_steps_in_a_row_stop_the_run_pointing_at_the_cause(tmp_path):
    with pytest.raises(HrjaxError) as info:
        run(tiny_config(20, max_nonfinite_in_a_row=3), tmp_path, NaNPairs(range(64)))
    message = str(info.value)
    assert message.startswith("steps 1-3: 3 steps in a row had a non-finite loss")
    assert "optim.learning_rate" in message and "NaN" in message and "\n" not in message
    with Checkpointer(tmp_path) as checkpointer:
        assert checkpointer.latest_step() is not None  # saved at exit, as at any failure


def test_the_count_of_non_finite_steps_in_a_row_survives_a_resume(tmp_path):
    # Two non-finite steps, then a resume: the third in a row stops the run at step 3, as a
    # straight run does (a count started afresh would stop at step 5).
    run(tiny_config(2, max_nonfinite_in_a_row=3), tmp_path, NaNPairs(range(64)))
    with Checkpointer(tmp_path) as checkpointer:
        assert checkpointer.read_meta(2)["nonfinite_in_a_row"] == 2
    with pytest.raises(HrjaxError) as info:
        run(tiny_config(20, max_nonfinite_in_a_row=3), tmp_path, NaNPairs(range(64)))
    assert str(info.value).startswith("steps 1-3: 3 steps in a row had a non-finite loss")


# --- predict on a folder with an unreadable frame -------------------------------------------

def frame_folder(tmp_path, count=6, corrupt=3):
    """Frames whose every pixel is 25 * index (PNG), a calib.txt, frame ``corrupt`` truncated."""
    import cv2

    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(count):
        cv2.imwrite(str(folder / f"{i:06d}.png"), np.full((32, 64, 3), 25 * i, np.uint8))
    (tmp_path / "calib.txt").write_text("P0: 50 0 32 0 0 50 16 0 0 0 1 0\n")
    bad = folder / f"{corrupt:06d}.png"
    bad.write_bytes(bad.read_bytes()[:30])
    return folder, bad


class MeanShiftPredictor:
    """A stand-in predictor: depth 1, a motion whose x translation is the pair's brightness step."""

    batch_size = 2

    def predict_depth(self, images):
        return np.ones(images.shape[:3], np.float32)

    def predict_poses(self, target, reference, K):
        T = np.tile(np.eye(4, dtype=np.float32), (len(target), 1, 1))
        T[:, 0, 3] = target.mean(axis=(1, 2, 3)) - reference.mean(axis=(1, 2, 3))
        return T


def test_predict_sequence_leaves_out_an_unreadable_frame_and_bridges_the_gap(tmp_path):
    from hrjax.data import make_frame_reader
    from hrjax.inference import predict_sequence

    folder, bad = frame_folder(tmp_path)
    reader = make_frame_reader("folder", folder, 32, 64, intrinsics_file=tmp_path / "calib.txt")
    reported = []
    prediction = predict_sequence(MeanShiftPredictor(), reader, on_unreadable=lambda i, err: reported.append((i, str(err))))
    assert [i for i, _ in reported] == [3] and bad.name in reported[0][1]
    assert prediction.frame_indices.tolist() == [0, 1, 2, 4, 5] and len(prediction.poses) == 5
    np.testing.assert_allclose(prediction.T_ref_from_tgt[:, 0, 3], np.array([25, 25, 50, 25]) / 255, atol=1e-6)
    with pytest.raises(HrjaxError, match=bad.name):
        predict_sequence(MeanShiftPredictor(), reader)


def test_write_missing_names_the_frames_and_the_bridged_pairs(tmp_path):
    from hrjax.commands.predict import write_missing

    names = [f"{i:06d}" for i in range(7)]
    write_missing(tmp_path / "m.txt", [(3, "cannot decode"), (4, "cannot decode")], names, np.array([0, 1, 2, 5, 6]))
    rows = [line for line in (tmp_path / "m.txt").read_text().splitlines() if not line.startswith("#")]
    assert rows == ["3 000003 cannot decode", "4 000004 cannot decode"]
    assert "bridged by (000002, 000005)" in (tmp_path / "m.txt").read_text()
