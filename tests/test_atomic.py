"""Atomic writes (`spvt_rl.atomic`): a killed or failing writer never leaves a file that looks
complete, and the old file survives until the new one is whole."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from spvt_rl import atomic
from tests.conftest import REPO_ROOT

# a writer that is SIGKILLed in the middle of a CSV: rows go out slowly, each one flushed
_SLOW_WRITER = """
import sys, time
from spvt_rl.atomic import atomic_open
with atomic_open(sys.argv[1], newline="") as fh:
    for i in range(10_000):
        fh.write(f"{i},{i * i}\\n")
        fh.flush()
        if i == 3:
            print("writing", flush=True)
        time.sleep(0.01)
"""


@pytest.mark.parametrize("existing", [False, True])
def test_a_killed_writer_leaves_the_old_file_or_none(tmp_path, existing):
    target = tmp_path / "spv_steps.csv"
    if existing:
        target.write_text("anchor\n5\n")
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_WRITER, str(target)],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
    )  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "writing"  # rows are on disk by now
        time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    if existing:
        assert target.read_text() == "anchor\n5\n"
    else:
        assert not target.exists()
    leftovers = [p.name for p in tmp_path.iterdir() if p != target]
    assert leftovers == [atomic.temporary_sibling(target).name.replace(
        str(os.getpid()), str(proc.pid))]  # fmt: skip
    assert leftovers[0].startswith(".") and ".tmp-" in leftovers[0]  # hidden, never the name


def test_an_exception_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    target = tmp_path / "summary.md"
    atomic.write_text(target, "old\n")
    with pytest.raises(RuntimeError, match="boom"), atomic.atomic_open(target) as fh:
        fh.write("half of the new")
        raise RuntimeError("boom")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.md"]


def test_writers_replace_whole_files(tmp_path):
    csv_path = atomic.write_text(tmp_path / "a" / "b.csv", "x\n1\n")  # parents are made
    assert csv_path.read_text() == "x\n1\n"
    ckpt = atomic.torch_save({"w": torch.ones(2)}, tmp_path / "c.pt")
    assert torch.equal(torch.load(ckpt, weights_only=True)["w"], torch.ones(2))
    with atomic.atomic_path(tmp_path / "fig.png") as tmp:
        assert tmp.suffix == ".png"  # savefig picks the format from the suffix
        tmp.write_bytes(b"png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "c.pt", "fig.png"]
    with pytest.raises(ValueError, match="mode"), atomic.atomic_open(tmp_path / "x", "a"):
        pass
