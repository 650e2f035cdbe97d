"""rl.schedule.Schedule: the positions each assignment hands out, against their definitions."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rl.schedule import Schedule

masks = st.lists(st.lists(st.booleans(), min_size=5, max_size=5), min_size=1, max_size=12)


@settings(max_examples=50, deadline=None)
@given(masks)
def test_shared_hands_out_consecutive_positions_in_row_order(steps):
    s = Schedule(5, assign="shared")
    s.restart()
    expected = 0
    for m in steps:
        idx, has = s.take(torch.tensor(m))
        got = idx[torch.tensor(m)].tolist()
        assert got == list(range(expected, expected + sum(m)))
        assert (idx[~torch.tensor(m)] == -1).all() and has.tolist() == m
        expected += sum(m)


@settings(max_examples=50, deadline=None)
@given(masks)
def test_strided_row_streams_do_not_depend_on_other_rows(steps):
    s = Schedule(5, assign="strided")
    s.restart(seed=3)
    count = np.zeros(5, dtype=int)
    for m in steps:
        idx, _ = s.take(torch.tensor(m))
        for i in np.flatnonzero(m):
            assert idx[i] == count[i] * 5 + i
            count[i] += 1
    assert s.seed == 3


def test_epoch_limit_order_and_cycle():
    s = Schedule(4, assign="shared", size=6, limit=6)
    s.restart(order=[5, 4, 3, 2, 1, 0])
    idx, has = s.take(torch.ones(4, dtype=torch.bool))
    assert idx.tolist() == [5, 4, 3, 2] and not s.exhausted()
    idx, has = s.take(torch.ones(4, dtype=torch.bool))
    assert idx.tolist() == [1, 0, -1, -1] and has.tolist() == [True, True, False, False] and s.exhausted()
    st_ = Schedule(4, assign="strided", size=6)
    st_.restart()
    assert st_.cycle_length() == 3                       # row 0 visits 0, 4, 2, then 0 again
    assert [st_.take(torch.tensor([True, False, False, False]))[0][0].item() for _ in range(4)] == [0, 4, 2, 0]
    with pytest.raises(ValueError, match="permutation"):
        s.restart(order=[0, 0, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="assign"):
        Schedule(2, assign="random")
