"""Bound-engine tests run many tiny tensor ops: one thread avoids OpenMP oversubscription on
the shared 2-core machine (a 10-100x slowdown when other processes load it)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
