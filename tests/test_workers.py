"""Work beside the caller: ``sim/_workers.overlapped``, the blocks of ``biglide eval``."""

from __future__ import annotations

import threading
import time

import pandas as pd
import pytest

from biglide_jax.cli._eval import write_table
from biglide_jax.sim._workers import overlapped
from biglide_jax.studies._eval import evaluate, parse_gain_table


def test_overlapped_gives_every_result_once_the_first_from_the_callers_thread():
    caller = threading.get_ident()
    threads = {}

    def square(i):
        threads[i] = threading.get_ident()
        return i * i

    got = dict(overlapped(square, [(i,) for i in range(7)]))
    assert got == {i: i * i for i in range(7)}
    assert threads[0] == caller  # it compiles what the others share, before they start
    assert all(threads[i] != caller for i in range(1, 7))
    assert len(set(threads[i] for i in range(1, 7))) <= 2  # two blocks in flight at most
    assert list(overlapped(square, [])) == []


def test_overlapped_raises_a_blocks_error_and_drops_the_blocks_not_begun():
    started = []

    def block(i):
        started.append(i)
        if i == 1:
            raise ValueError("block 1")
        time.sleep(0.05)
        return i

    with pytest.raises(ValueError, match="block 1"):
        for _ in overlapped(block, [(i,) for i in range(20)], in_flight=2):
            pass
    assert len(started) < 20  # the rest were cancelled, not run


def test_eval_blocks_overlapped_give_the_table_of_one_block(tmp_path):
    table = parse_gain_table(pd.DataFrame({"gp": ["235", "150", "9", "400", "300"],
                                           "gd": ["23.5", "15", "3", "40", "30"],
                                           "gi": ["784", "500", "10", "1500", "900"]}), "pid-joint")
    kw = dict(trajectories=("T2", "T3"), dms=(0.0, 0.4), plant="rigid")
    one = evaluate("pid-joint", table, **kw, chunk=1000)
    blocks = evaluate("pid-joint", table, **kw, chunk=3)  # 20 rollouts in 7 blocks, 2 at once
    write_table(one, tmp_path / "one.csv")
    write_table(blocks, tmp_path / "blocks.csv")
    assert (tmp_path / "one.csv").read_bytes() == (tmp_path / "blocks.csv").read_bytes()
    assert blocks.attrs["rollouts"] == 20
