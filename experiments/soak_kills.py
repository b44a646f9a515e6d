"""Kill -9 soak: `python -m hrjax train --config cpu_test` killed again and again, then compared
with an uninterrupted run of the same steps.

    python -m experiments.soak_kills --kills 20 --steps 120 --checkpoint-every 5 --out soak_out
    python -m experiments.soak_kills --minutes 30 ...

Each life of the trainer is killed with SIGKILL at one of these kinds of moment, drawn at
random: while it trains (``train``: a random delay after its first new step), during a
checkpoint save (``save``: as soon as an Orbax temporary folder appears) or while it starts
(``startup``: a random delay after the launch: imports, restore, compilation); ``step`` (a
random step up to two checkpoint intervals on, for the tests: independent of the machine's
speed) is not drawn by default. After the last kill the run is left to finish. Reports
(OUT/soak.json and OUT/soak.md): kills survived, steps lost per kill (the last step logged
before the kill minus the step the next life resumed from), whether the final train state is
bit-identical to the uninterrupted run's, and the checkpoint folder's disk use after each kill.
All lives share a compilation cache in OUT/cache, so a restart does not recompile.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MODES = ("train", "save", "startup")  # drawn by default
ALL_MODES = (*MODES, "step")


def trainer_env(cache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    # JAX's compilation cache only: the C++ kernels stay in the machine's hrjax cache (built once).
    env.update(JAX_PLATFORMS="cpu", JAX_DISABLE_MOST_OPTIMIZATIONS="1", HRJAX_COMPILATION_CACHE="1",
               JAX_COMPILATION_CACHE_DIR=str(cache), PYTHONPATH=str(REPO))
    return env


# --sync-checkpoints: each save finishes before the next step
SYNC_OVERRIDES = ("train.async_checkpoints=false",)


def train_command(workdir: Path, steps: int, checkpoint_every: int, overrides=()) -> list[str]:
    return [sys.executable, "-m", "hrjax", "train", "--config", "cpu_test", "--workdir", str(workdir),
            "--steps", str(steps), "--no-progress", "--set", f"train.checkpoint_every={checkpoint_every}",
            "train.keep_checkpoints=3", *overrides]


def logged_step(workdir: Path) -> int:
    """The last step in metrics.jsonl (0 before the first; a line cut by a kill is ignored)."""
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return 0
    step = 0
    for line in path.read_text().splitlines():
        try:
            step = max(step, int(json.loads(line).get("step", 0)))
        except (ValueError, AttributeError):
            continue
    return step


def checkpoint_entries(workdir: Path) -> tuple[list[int], list[str]]:
    """(finished checkpoint steps, names of unfinished saves) in DIR/checkpoints."""
    folder = workdir / "checkpoints"
    if not folder.is_dir():
        return [], []
    names = [p.name for p in folder.iterdir()]
    return sorted(int(n) for n in names if n.isdigit()), sorted(n for n in names if "tmp" in n)


def disk_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) if folder.is_dir() else 0


def _wait_for(condition, proc, timeout: float, poll: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        if condition():
            return True
        time.sleep(poll)
    return False


def one_life(workdir: Path, command: list[str], env: dict, mode: str | None, rng: random.Random,
             window: float, log: Path, timeout: float = 900.0, checkpoint_every: int = 5) -> dict:
    """Runs the trainer once; kills it (SIGKILL) at a ``mode`` moment, or lets it finish (None)."""
    before = logged_step(workdir)
    with open(log, "w") as err:
        proc = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err)
        started = time.monotonic()
        if mode is None:
            proc.wait(timeout=timeout)
        else:
            if mode == "startup":
                time.sleep(rng.uniform(1.0, window))
            elif mode == "step":
                target = before + rng.randint(1, 2 * checkpoint_every)
                _wait_for(lambda: logged_step(workdir) >= target, proc, timeout, 0.005)
            else:
                _wait_for(lambda: logged_step(workdir) > before, proc, timeout, 0.02)
                if mode == "train":
                    time.sleep(rng.uniform(0.0, window))
                else:  # "save": as soon as a save is in progress
                    _wait_for(lambda: bool(checkpoint_entries(workdir)[1]), proc, 10 * window, 0.002)
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
            proc.wait()
    finished, unfinished = checkpoint_entries(workdir)
    text = log.read_text()
    resumed = re.search(r"resuming from step (\d+)", text)
    notes = [line for line in text.splitlines()
             if re.search(r"does not restore|unfinished save|taking over the lock|WARNING: checkpoint", line)]
    return {
        "mode": mode, "killed": proc.returncode == -signal.SIGKILL, "returncode": proc.returncode,
        "seconds": round(time.monotonic() - started, 2), "resumed_from": int(resumed.group(1)) if resumed else None,
        "last_logged_step": logged_step(workdir), "checkpoints": finished, "unfinished_saves": unfinished,
        "checkpoint_bytes": disk_bytes(workdir / "checkpoints"), "notes": notes,
        "error": text.strip().splitlines()[-1] if proc.returncode not in (0, -signal.SIGKILL) and text.strip() else "",
    }


def kill_loop(workdir: Path, *, steps: int, checkpoint_every: int, kills: int | None = None,
              minutes: float | None = None, seed: int = 0, window: float = 4.0, modes=MODES,
              cycle: bool = False, cache: Path | None = None, logs: Path | None = None,
              overrides=()) -> list[dict]:
    """Lives of the trainer in ``workdir``: killed ``kills`` times (or for ``minutes``), then one
    that finishes. ``modes`` drawn at random, or in turn with ``cycle``. Returns one record per
    life; ``steps_lost`` on the killed ones."""
    rng = random.Random(seed)
    cache = cache or workdir.parent / "cache"
    logs = logs or workdir.parent / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = trainer_env(cache)
    command = train_command(workdir, steps, checkpoint_every, overrides)
    deadline = None if minutes is None else time.monotonic() + 60 * minutes
    lives = []
    while (kills is None or len(lives) < kills) and (deadline is None or time.monotonic() < deadline):
        mode = modes[len(lives) % len(modes)] if cycle else rng.choice(modes)
        life = one_life(workdir, command, env, mode, rng, window, logs / f"life_{len(lives):03d}.err",
                        checkpoint_every=checkpoint_every)
        lives.append(life)
        print(json.dumps({k: life[k] for k in ("mode", "killed", "resumed_from", "last_logged_step", "checkpoints",
                                                "unfinished_saves")}), flush=True)
        if not life["killed"]:
            break  # finished (or failed) before the kill
    if not lives or lives[-1]["killed"]:
        lives.append(one_life(workdir, command, env, None, rng, window, logs / f"life_{len(lives):03d}.err"))
    count_steps_lost(lives)
    return lives


def count_steps_lost(lives: list[dict]) -> None:
    """Sets ``steps_lost`` on every killed life: the last step it logged minus the step the next
    life that trains resumed from (0: a fresh start, no checkpoint finished yet).

    A life killed in "startup" mode dies within ``window`` seconds of its launch, long before its
    imports and compile end, so it trains nothing and loses nothing (0); it is skipped when
    looking for the next resume, since it never reaches one (it would otherwise read as a resume
    from step 0 and count its predecessor's loss again, or the whole run)."""
    def trains(life: dict) -> bool:
        return not life["killed"] or life["mode"] != "startup"

    for i, life in enumerate(lives):
        if not life["killed"]:
            continue
        if not trains(life):
            life["steps_lost"] = 0
            continue
        following = next((later for later in lives[i + 1:] if trains(later)), None)
        if following is not None:
            start = following["resumed_from"] or 0
            life["steps_lost"] = max(0, life["last_logged_step"] - start)


def straight_run(workdir: Path, *, steps: int, checkpoint_every: int, cache: Path, overrides=()) -> dict:
    started = time.monotonic()
    proc = subprocess.run(train_command(workdir, steps, checkpoint_every, overrides), cwd=REPO, env=trainer_env(cache),
                          capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(f"the uninterrupted run failed: {proc.stderr.strip().splitlines()[-1:]}")
    return {"seconds": round(time.monotonic() - started, 1)}


def final_arrays(workdir: Path, step: int) -> dict:
    """{dotted name: array} of the whole train state of checkpoint ``step`` (params, BatchNorm
    statistics, Adam moments, step, key, counters)."""
    import numpy as np

    from hrjax.config import from_dict
    from hrjax.train.checkpoint import Checkpointer, flatten_state, read_workdir_config
    from hrjax.train.state import abstract_train_state

    config = from_dict(read_workdir_config(workdir))
    _, template = abstract_train_state(config)
    with Checkpointer(workdir, read_only=True) as checkpointer:
        state, _ = checkpointer.restore(template, config, step=step)
    return {k: np.asarray(v) for k, v in flatten_state(state).items()}


def compare_final(killed: Path, straight: Path, step: int) -> dict:
    import numpy as np

    a, b = final_arrays(killed, step), final_arrays(straight, step)
    different = sorted(k for k in a.keys() | b.keys() if k not in a or k not in b or not np.array_equal(a[k], b[k]))
    losses = [[json.loads(line)["loss"] for line in (w / "metrics.jsonl").read_text().splitlines()
               if "loss" in json.loads(line)] for w in (killed, straight)]
    return {"bit_identical": not different, "arrays": len(a), "different": different[:5],
            "metrics_losses_identical": losses[0] == losses[1]}


def summary(lives: list[dict], comparison: dict, args: dict) -> dict:
    killed = [life for life in lives if life["killed"]]
    lost = [life["steps_lost"] for life in killed if "steps_lost" in life and life["mode"] != "startup"]
    return {
        "command": args["command"], "steps": args["steps"], "checkpoint_every": args["checkpoint_every"],
        "async_checkpoints": args.get("async_checkpoints", True),
        "kills": len(killed), "kills_by_mode": {m: sum(life["mode"] == m for life in killed) for m in ALL_MODES},
        "survived": lives[-1]["returncode"] == 0 and lives[-1]["last_logged_step"] == args["steps"],
        "steps_lost": {"per_kill": lost, "max": max(lost, default=0), "mean": sum(lost) / max(len(lost), 1),
                       "over_checkpoint_every": sum(n > args["checkpoint_every"] for n in lost)},
        "checkpoint_bytes": {"after_each_life": [life["checkpoint_bytes"] for life in lives],
                             "max": max(life["checkpoint_bytes"] for life in lives)},
        "unfinished_saves_seen_after_kills": sum(bool(life["unfinished_saves"]) for life in killed),
        "notes": sorted({re.sub(r"\d+", "N", n.split(": ", 1)[-1])[:120] for life in lives for n in life["notes"]}),
        **comparison,
        "seconds": args["seconds"],
    }


def markdown(result: dict) -> str:
    lost = result["steps_lost"]
    mb = [b / 2**20 for b in result["checkpoint_bytes"]["after_each_life"]]
    return "\n".join([
        "# Kill -9 soak", "", f"`{result['command']}`", "",
        f"- kills survived: {result['kills']} ({', '.join(f'{k} {v}' for k, v in result['kills_by_mode'].items())}); "
        f"run finished: {result['survived']}",
        f"- final train state bit-identical to the uninterrupted run: {result['bit_identical']} "
        f"({result['arrays']} arrays); metrics.jsonl losses identical: {result['metrics_losses_identical']}",
        f"- steps lost per kill after training began (start-up kills lose nothing): max {lost['max']}, "
        f"mean {lost['mean']:.1f} (checkpoint_every {result['checkpoint_every']}, "
        f"{'asynchronous' if result.get('async_checkpoints', True) else 'synchronous'} saves; "
        f"{lost['over_checkpoint_every']} of {len(lost['per_kill'])} lost more): {lost['per_kill']}",
        f"- checkpoint disk use after each life (MiB): {', '.join(f'{x:.2f}' for x in mb)}",
        f"- kills that left an unfinished save behind: {result['unfinished_saves_seen_after_kills']}",
        f"- messages seen: {'; '.join(result['notes']) or 'none'}",
        f"- wall time: {result['seconds']:.0f} s", "",
    ])


def write_reports(out: Path, result: dict, lives: list[dict]) -> None:
    """OUT/soak.json (the summary with every life) and OUT/soak.md, which is also printed."""
    (out / "soak.json").write_text(json.dumps({**result, "lives": lives}, indent=2) + "\n")
    (out / "soak.md").write_text(markdown(result))
    print(markdown(result))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, help="kill this many times (default 20 unless --minutes)")
    parser.add_argument("--minutes", type=float, help="kill for this long instead")
    parser.add_argument("--steps", type=int, default=120, help="steps of the run (enough not to finish early)")
    parser.add_argument("--checkpoint-every", type=int, default=5)
    parser.add_argument("--window", type=float, default=4.0, help="seconds: kill delays are drawn below this")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sync-checkpoints", action="store_true",
                        help="train.async_checkpoints=false: each save finishes before the next step")
    parser.add_argument("--out", type=Path, default=Path("soak_out"))
    parser.add_argument("--recount", action="store_true",
                        help="only count the steps lost again from OUT/soak.json's lives and rewrite its reports")
    args = parser.parse_args(argv)
    if args.recount:
        result = json.loads((args.out / "soak.json").read_text())
        lives = result.pop("lives")
        for life in lives:
            life.pop("steps_lost", None)
        count_steps_lost(lives)
        comparison = {k: result[k] for k in ("bit_identical", "arrays", "different", "metrics_losses_identical")}
        result = summary(lives, comparison, {"command": result["command"], "steps": result["steps"],
                                             "checkpoint_every": result["checkpoint_every"],
                                             "async_checkpoints": result.get("async_checkpoints", True),
                                             "seconds": result["seconds"]})
        write_reports(args.out, result, lives)
        return 0
    kills = args.kills if args.kills is not None or args.minutes is not None else 20
    out = args.out.absolute()
    shutil.rmtree(out / "killed", ignore_errors=True)
    shutil.rmtree(out / "straight", ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    overrides = SYNC_OVERRIDES if args.sync_checkpoints else ()
    started = time.monotonic()
    lives = kill_loop(out / "killed", steps=args.steps, checkpoint_every=args.checkpoint_every, kills=kills,
                      minutes=args.minutes, seed=args.seed, window=args.window, cache=out / "cache", logs=out / "logs",
                      overrides=overrides)
    straight_run(out / "straight", steps=args.steps, checkpoint_every=args.checkpoint_every, cache=out / "cache",
                 overrides=overrides)
    comparison = compare_final(out / "killed", out / "straight", args.steps)
    command = " ".join(["python", "-m", "experiments.soak_kills", *(sys.argv[1:] if argv is None else argv)])
    result = summary(lives, comparison, {"command": command, "steps": args.steps,
                                         "checkpoint_every": args.checkpoint_every,
                                         "async_checkpoints": not args.sync_checkpoints,
                                         "seconds": time.monotonic() - started})
    write_reports(out, result, lives)
    return 0 if result["bit_identical"] and result["survived"] else 1


if __name__ == "__main__":
    sys.exit(main())
