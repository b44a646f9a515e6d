"""BatchIterator: epoch permutations, flips and resumption as a pure function of (seed, position)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from hrjax.data import KittiOdometryPairs
from hrjax.data import synthetic as S
from hrjax.data.pipeline import BatchIterator, epoch_order
from hrjax.errors import HrjaxError


class CodedSource:
    """Example i carries i in every pixel (and the flip in K[2, 0]), so batches reveal their order."""

    def __init__(self, size, fail_at=None):
        self.size = size
        self.fail_at = fail_at
        self.threads = set()

    def __len__(self):
        return self.size

    def load(self, index, flip=False):
        self.threads.add(threading.get_ident())
        if index == self.fail_at:
            raise HrjaxError(f"cannot decode image: frame_{index}.png")
        image = np.full((2, 3, 3), index, np.float32)
        K = np.eye(3, dtype=np.float32)
        K[2, 0] = float(flip)  # (a marker, not a real K)
        return {"target": image, "reference": image + 0.5, "K": K}


def _stream(iterator, count):
    batches = [next(iterator) for _ in range(count)]
    return np.concatenate([b["target"][:, 0, 0, 0] for b in batches]).astype(int), np.concatenate(
        [b["K"][:, 2, 0] for b in batches]
    ).astype(bool)


def test_each_epoch_is_a_permutation_and_batches_straddle_epochs():
    source = CodedSource(10)
    with BatchIterator(source, batch_size=4, seed=3, num_threads=2) as iterator:
        indices, flips = _stream(iterator, 10)  # 40 examples = 4 epochs
        assert iterator.position == 10
    for epoch in range(4):
        assert sorted(indices[10 * epoch : 10 * (epoch + 1)]) == list(range(10))
        order, coins = epoch_order(3, epoch, 10)
        np.testing.assert_array_equal(indices[10 * epoch : 10 * (epoch + 1)], order)
        np.testing.assert_array_equal(flips[10 * epoch : 10 * (epoch + 1)], coins)
    assert not np.array_equal(indices[:10], indices[10:20])  # a new permutation each epoch
    assert 0.2 < flips.mean() < 0.8
    assert len(source.threads) >= 1


def test_resuming_at_a_position_gives_the_same_batches():
    straight = BatchIterator(CodedSource(7), batch_size=3, seed=11)
    full = [next(straight) for _ in range(9)]
    straight.close()
    resumed = BatchIterator(CodedSource(7), batch_size=3, seed=11, position=4, num_threads=3)
    assert resumed.position == 4
    for expected in full[4:]:
        batch = next(resumed)
        for key in ("target", "reference", "K"):
            np.testing.assert_array_equal(batch[key], expected[key])
    assert resumed.position == 9
    resumed.close()
    with pytest.raises(StopIteration):
        next(resumed)


def test_seed_and_flip_options():
    a, fa = _stream(BatchIterator(CodedSource(12), 4, seed=0), 3)
    b, fb = _stream(BatchIterator(CodedSource(12), 4, seed=1), 3)
    assert not np.array_equal(a, b)
    _, no_flips = _stream(BatchIterator(CodedSource(12), 4, seed=0, flip=False), 3)
    assert not no_flips.any() and fa.any()


def test_errors_propagate_and_arguments_are_checked():
    source = CodedSource(4, fail_at=2)
    iterator = BatchIterator(source, batch_size=2, seed=0)
    order, _ = epoch_order(0, 0, 4)
    failing = list(order).index(2) // 2  # the batch holding example 2
    for _ in range(failing):
        next(iterator)
    for _ in range(2):  # the failing batch fails again, the position does not move
        with pytest.raises(HrjaxError, match="frame_2.png"):
            next(iterator)
        assert iterator.position == failing
    source.fail_at = None
    batch = next(iterator)
    assert sorted(batch["target"][:, 0, 0, 0].astype(int)) == sorted(order[2 * failing : 2 * failing + 2])
    iterator.close()
    with pytest.raises(HrjaxError, match="batch_size"):
        BatchIterator(CodedSource(4), batch_size=0, seed=0)
    with pytest.raises(HrjaxError, match="empty"):
        BatchIterator(CodedSource(0), batch_size=1, seed=0)
    with pytest.raises(HrjaxError, match="position"):
        BatchIterator(CodedSource(4), batch_size=1, seed=0, position=-1)


def test_batches_of_a_real_source_match_its_examples(tmp_path):
    root = S.write_dataset(tmp_path / "syn", 1, 5, 16, 48, seed=2)
    source = KittiOdometryPairs(root, [0], 16, 48)
    with BatchIterator(source, batch_size=3, seed=5, position=1, num_threads=2) as iterator:
        examples = iterator.examples(1)
        batch = next(iterator)
    assert batch["target"].shape == (3, 16, 48, 3) and batch["K"].shape == (3, 3, 3)
    assert batch["target"].dtype == np.float32
    for j, (index, flip) in enumerate(examples):
        expected = source.load(index, flip)
        for key in ("target", "reference", "K"):
            np.testing.assert_array_equal(batch[key][j], expected[key])
