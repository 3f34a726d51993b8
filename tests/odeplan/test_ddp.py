"""Multi-process training through torchrun + DDP (gloo, 2 CPU processes)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).parent))
from test_train import make_trainer


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def torchrun(out: Path, *args: str) -> None:
    """The worker under torchrun with 2 CPU processes."""
    worker = Path(__file__).parent / "ddp_worker.py"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(worker), str(out), *args]  # fmt: skip
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]


def test_two_processes_keep_identical_weights(tmp_path):
    torchrun(tmp_path, "5")
    a, b = load_file(str(tmp_path / "rank0.safetensors")), load_file(str(tmp_path / "rank1.safetensors"))
    initial = make_trainer(tmp_path / "fresh", steps=5).model.state_dict()
    moved = False
    for name in a:
        assert torch.equal(a[name], b[name]), name
        moved |= not torch.equal(a[name], initial[name])
    assert moved, "the weights never changed: no training happened"
    assert (tmp_path / "checkpoint" / "config.json").exists()  # written by rank 0


def test_a_resumed_two_process_run_continues_exactly(tmp_path):
    """6 steps straight, against 3 steps, a new torchrun resuming from the checkpoint, 3 more:
    the same weights, because every rank takes back its own sample generator (rank 1 does not
    draw rank 0's samples again), and the log holds each step once."""
    torchrun(tmp_path / "straight", "6")
    torchrun(tmp_path / "halves", "6", "3")
    torchrun(tmp_path / "halves", "6", "--resume")
    straight = load_file(str(tmp_path / "straight" / "rank0.safetensors"))
    resumed = load_file(str(tmp_path / "halves" / "rank0.safetensors"))
    for name in straight:
        assert torch.equal(straight[name], resumed[name]), name
    steps = [row.split(",")[0] for row in (tmp_path / "halves" / "log.csv").read_text().splitlines()[1:]]
    assert steps == [str(k) for k in range(1, 7)]
