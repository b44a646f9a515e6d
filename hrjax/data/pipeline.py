"""Batches for training: a deterministic, resumable stream decoded on a thread pool.

The stream is a pure function of (seed, position): example k of the stream (k = position *
batch_size + j) comes from epoch e = k // N at slot i = k % N, its source index is
``permutation(seed, e)[i]`` and its flip ``coin(seed, e)[i]``. Resuming at ``position`` gives
exactly the batches a straight run would have produced from there (batches may straddle epochs).

An example that cannot be read (``max_skipped`` set: a missing, truncated or corrupt frame) is
replaced by the next source index that loads (i + 1, i + 2, ... with the same flip), so the
stream stays a function of (seed, position, the set of unreadable files): a resume handed the
unreadable examples found so far (``known_unreadable``) gives the same batches and counts.
"""

from __future__ import annotations

import collections
import sys
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Protocol

import numpy as np

from hrjax.errors import HrjaxError


class PairSourceLike(Protocol):
    def __len__(self) -> int: ...

    def load(self, index: int, flip: bool = False) -> dict[str, np.ndarray]: ...


def epoch_order(seed: int, epoch: int, size: int, flip: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(indices (size,), flips (size,) bool) of one epoch: a permutation and fair coins."""
    rng = np.random.default_rng([int(seed), int(epoch)])
    order = rng.permutation(size)
    flips = rng.random(size) < 0.5 if flip else np.zeros(size, bool)
    return order, flips


class BatchIterator:
    """Infinite iterator over batches ``{"target", "reference", "K"}`` of stacked NumPy arrays.

    Args:
      source: anything with ``len`` and ``load(index, flip)`` (a PairSource).
      batch_size: examples per batch.
      seed: fixes the epoch permutations and the flips.
      position: number of batches already consumed (resume point).
      num_threads: decoding threads; ``prefetch`` batches are decoded ahead.
      flip: random horizontal flips (probability 1/2).

      shard: (index, count): this host's part of every batch. The stream is the one of the
        whole (global) batch; each of the ``count`` hosts loads slice ``index`` of it, so N hosts
        together see exactly the batches one host would.
      max_skipped: None: a failing ``load`` raises (the batch comes next again). A number: an
        example whose load raises HrjaxError or OSError (an unreadable frame) is replaced by the
        next index that loads, with one warning naming the file (``warn``, default stderr); more
        than ``max_skipped`` distinct unreadable examples is an HrjaxError.
      known_unreadable: (index, reason) pairs found earlier (a checkpoint's), skipped at once.
      exchange: several hosts: ``exchange(unreadable)`` returns the union of every host's
        {index: reason} (a collective: each host calls it once per batch, in step). The count,
        the checkpointed set and the ``max_skipped`` stop are then the run's, not this host's,
        so every host stops at the same batch instead of one leaving the others in a collective.

    ``.position`` counts the batches yielded so far (including the resume offset). Call
    ``close()`` (or use it as a context manager) to stop the threads.
    """

    def __init__(self, source: PairSourceLike, batch_size: int, seed: int, position: int = 0,
                 num_threads: int = 2, flip: bool = True, prefetch: int = 2,
                 shard: tuple[int, int] = (0, 1), max_skipped: int | None = None,
                 known_unreadable: Iterable[tuple[int, str]] = (),
                 warn: Callable[[str], None] | None = None,
                 exchange: Callable[[dict[int, str]], dict[int, str]] | None = None):
        if batch_size < 1:
            raise HrjaxError(f"batch_size must be positive, got {batch_size}")
        index, count = (int(x) for x in shard)
        if count < 1 or not 0 <= index < count or batch_size % count:
            raise HrjaxError(f"shard {shard}: a batch of {batch_size} must split evenly over the hosts")
        self.shard = (index, count)
        if position < 0:
            raise HrjaxError(f"position must be non-negative, got {position}")
        self.size = len(source)
        if self.size < 1:
            raise HrjaxError("BatchIterator: the data source is empty")
        self.source = source
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.flip = bool(flip)
        self.position = int(position)
        self._prefetch = max(1, int(prefetch))
        self._next_to_submit = self.position
        self._pending: collections.deque[list[Future]] = collections.deque()
        self._epochs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.max_skipped = None if max_skipped is None else int(max_skipped)
        # unreadable: what the yielded batches met (checkpointed); _seen: also the prefetched ones'
        self.unreadable: dict[int, str] = {int(i): str(r) for i, r in known_unreadable}
        self._seen = dict(self.unreadable)
        self._seen_lock = threading.Lock()
        self._warn = warn or (lambda line: print(line, file=sys.stderr, flush=True))
        self._exchange = exchange
        self._pool = ThreadPoolExecutor(max(1, int(num_threads)), thread_name_prefix="hrjax-data")
        self._closed = False

    def examples(self, position: int) -> list[tuple[int, bool]]:
        """(source index, flip) of every example this host loads of batch ``position``."""
        index, count = self.shard
        local = self.batch_size // count
        first = position * self.batch_size + index * local
        out = []
        for k in range(first, first + local):
            epoch, slot = divmod(k, self.size)
            if epoch not in self._epochs:
                if len(self._epochs) > 4:  # only neighbouring epochs are ever needed
                    self._epochs.pop(min(self._epochs))
                self._epochs[epoch] = epoch_order(self.seed, epoch, self.size, self.flip)
            order, flips = self._epochs[epoch]
            out.append((int(order[slot]), bool(flips[slot])))
        return out

    @property
    def skipped(self) -> int:
        """Distinct unreadable examples met by the batches yielded so far (resumes included)."""
        return len(self.unreadable)

    def _load_or_replace(self, index: int, flip: bool) -> tuple[dict[str, np.ndarray], dict[int, str]]:
        """(example, {index: reason} met on the way): ``index``, else the next index that loads."""
        if self.max_skipped is None:
            return self.source.load(index, flip), {}
        met: dict[int, str] = {}
        for offset in range(self.size):
            candidate = (index + offset) % self.size
            with self._seen_lock:
                reason = self._seen.get(candidate)
            if reason is not None:
                met[candidate] = reason
                continue
            try:
                return self.source.load(candidate, flip), met
            except (HrjaxError, OSError) as err:
                met[candidate] = " ".join(str(err).split())
                with self._seen_lock:
                    self._seen[candidate] = met[candidate]
            if len(met) > self.max_skipped:
                break  # __next__ reports it
        return None, met

    def _take(self, met: dict[int, str]) -> None:
        """Counts and warns about the unreadable examples a yielded batch met."""
        for index, reason in met.items():
            if index not in self.unreadable:
                self.unreadable[index] = reason
                self._warn(f"hrjax: warning: skipping example {index}: {reason}")

    def _check_budget(self) -> None:
        """With ``exchange``, first the union of the hosts' unreadable examples."""
        if self._exchange is not None:
            self.unreadable = dict(self._exchange(dict(self.unreadable)))
            with self._seen_lock:
                self._seen.update(self.unreadable)
        if self.max_skipped is not None and len(self.unreadable) > self.max_skipped:
            last = list(self.unreadable.values())[-1]
            raise HrjaxError(
                f"more than data.max_skipped={self.max_skipped} unreadable examples ({len(self.unreadable)}, "
                f"the last: {last}); repair or remove the files, or raise data.max_skipped")

    def _fill(self) -> None:
        while len(self._pending) < self._prefetch:
            batch = self.examples(self._next_to_submit)
            self._pending.append([self._pool.submit(self._load_or_replace, i, f) for i, f in batch])
            self._next_to_submit += 1

    def __iter__(self) -> BatchIterator:
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self._closed:
            raise StopIteration
        self._fill()
        futures = self._pending.popleft()
        try:
            loaded = [f.result() for f in futures]
            for _, met in loaded:
                self._take(met)
            self._check_budget()
        except BaseException:
            # Keep the stream a function of the position: the failed batch comes next again.
            for pending in self._pending:
                for f in pending:
                    f.cancel()
            self._pending.clear()
            self._next_to_submit = self.position
            raise
        examples = [example for example, _ in loaded]
        self.position += 1
        self._fill()
        return {key: np.stack([e[key] for e in examples]) for key in examples[0]}

    def close(self) -> None:
        """Cancel prefetched work and stop the threads."""
        if self._closed:
            return
        self._closed = True
        for futures in self._pending:
            for f in futures:
                f.cancel()
        self._pending.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> BatchIterator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
