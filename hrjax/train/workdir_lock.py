"""One writer per work directory: DIR/.lock, held by the process that trains there.

The lock is an ``fcntl.flock`` on DIR/.lock, which the kernel releases when the process dies
(kill -9 included), and the file says who holds it (JSON: pid, host, command, started). A
second ``hrjax train`` or ``hrjax demo`` on the directory refuses with one line naming the
holder. A lock file left by a process that is gone is taken over with a one-line note; one
left by another host cannot be checked from here, so it is refused with the file to delete.
Within one process the lock is re-entrant (``hrjax demo`` holds it around ``train``).
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import socket
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

from hrjax.errors import HrjaxError

LOCK_FILE = ".lock"

_held: dict[Path, list] = {}  # lock path -> [open file, depth] of this process


def _holder_record(command: str) -> dict:
    now = datetime.datetime.now(datetime.timezone.utc)
    return {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
            "started": now.strftime("%Y-%m-%d %H:%M:%S UTC")}


def read_holder(path: Path) -> dict:
    """The JSON record of a lock file ({} when empty or unreadable)."""
    try:
        record = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _describe(holder: dict) -> str:
    return (f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')}"
            f" ({holder.get('command', 'hrjax')} since {holder.get('started', '?')})")


def _acquire(path: Path, command: str, note: Callable[[str], None]):
    file = open(path, "a+")
    try:
        fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = read_holder(path)
        file.close()
        raise HrjaxError(f"work directory {path.parent} is in use by {_describe(holder)}; "
                         f"wait for it or use another --workdir (lock: {path})") from None
    previous = read_holder(path)
    if previous:
        if previous.get("host") != socket.gethostname():
            file.close()
            raise HrjaxError(
                f"work directory {path.parent} is locked by {_describe(previous)}, which this host cannot "
                f"check; if that process is gone, delete {path}")
        gone = not _process_alive(int(previous.get("pid", 0) or 0)) or int(previous.get("pid", 0)) == os.getpid()
        state = "is gone" if gone else "no longer holds it"
        note(f"hrjax: taking over the lock of {path.parent} from {_describe(previous)}, which {state}")
    file.seek(0)
    file.truncate()
    file.write(json.dumps(_holder_record(command)) + "\n")
    file.flush()
    return file


def _release(path: Path, file) -> None:
    # Emptied, not removed: another process may have the file open and be waiting on it.
    file.seek(0)
    file.truncate()
    file.flush()
    fcntl.flock(file, fcntl.LOCK_UN)
    file.close()


@contextlib.contextmanager
def hold_workdir(workdir: str | Path, command: str = "hrjax train",
                 note: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Holds DIR/.lock while the block runs (re-entrant in one process); yields its path.

    Raises HrjaxError (one line, naming the holder's pid and host) when another live process
    holds it; ``note`` gets the one-line message of a stale lock taken over (default stderr).
    """
    note = note or (lambda line: print(line, file=sys.stderr, flush=True))
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / LOCK_FILE
    if path in _held:
        _held[path][1] += 1
    else:
        _held[path] = [_acquire(path, command, note), 1]
    try:
        yield path
    finally:
        _held[path][1] -= 1
        if _held[path][1] == 0:
            file, _ = _held.pop(path)
            _release(path, file)
