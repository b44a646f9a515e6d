"""What training shows and keeps: metrics.jsonl (and TensorBoard), the progress bar."""

from __future__ import annotations

import json
import sys
import time
import types

from hrjax.train.loop import MetricsLog, _ProgressBar


def test_metrics_go_to_tensorboard_when_a_writer_is_installed(tmp_path, monkeypatch):
    """With tensorboardX importable, every logged value is also a TensorBoard scalar."""
    calls = []

    class SummaryWriter:
        def __init__(self, logdir):
            calls.append(("open", logdir))

        def add_scalar(self, name, value, step):
            calls.append((name, value, step))

        def flush(self):
            calls.append(("flush",))

        def close(self):
            calls.append(("close",))

    monkeypatch.setitem(sys.modules, "tensorboardX", types.SimpleNamespace(SummaryWriter=SummaryWriter))
    with MetricsLog(tmp_path, resume_step=0) as log:
        log.write({"step": 3, "loss": 0.5, "photometric": 0.25})
    assert calls[0] == ("open", str(tmp_path / "tensorboard"))
    assert ("loss", 0.5, 3) in calls and ("photometric", 0.25, 3) in calls
    assert calls[-2:] == [("flush",), ("close",)]
    assert json.loads((tmp_path / "metrics.jsonl").read_text()) == {"step": 3, "loss": 0.5, "photometric": 0.25}


def test_metrics_of_steps_after_the_checkpoint_are_dropped_on_resume(tmp_path):
    lines = [json.dumps({"step": s, "loss": float(s)}) for s in (1, 2, 3, 4)] + ['{"step": 5, "lo']
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    with MetricsLog(tmp_path, resume_step=2) as log:
        log.write({"step": 3, "loss": 30.0})
    assert [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [
        {"step": 1, "loss": 1.0}, {"step": 2, "loss": 2.0}, {"step": 3, "loss": 30.0}]


def test_a_time_budget_shows_as_time_not_as_a_days_long_step_eta(capsys):
    started = time.perf_counter() - 30.0  # 30 s of the budget went to compiling
    with _ProgressBar(0, 1_000_000, 600.0, started) as bar:
        for step in range(1, 4):
            bar.step(step)
        time.sleep(2.0)  # an evaluation: outside the budget
        bar.pause(2.0)
        bar.step(4)
        bar.set_postfix({"loss": "0.5"})
    err = capsys.readouterr().err
    last = err.strip().split("\r")[-1]
    assert "/600 s" in last and "step=4" in last and "loss=0.5" in last, last
    assert "1000000" not in err
    seconds = float(last.split("|")[2].split("/")[0])
    assert 30.0 <= seconds < 31.9  # the compile time counts, the evaluation does not


def test_train_prints_the_pretrained_warning(tmp_path, capsys):
    from _train_fixtures import RandomPairs, TinyNet, tiny_loss

    from hrjax.config import load_config
    from hrjax.train.loop import train

    config = load_config("paper_table3b_augmentation", ["train.num_steps=0", "train.batch_size=4"])
    train(config, tmp_path, loss_fn=tiny_loss, model_fn=TinyNet, source=RandomPairs(), progress=False)
    err = capsys.readouterr().err
    assert "WARNING" in err and "RANDOM weights" in err and "tools/convert_resnet18.py" in err
