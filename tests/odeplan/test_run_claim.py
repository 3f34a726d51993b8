"""Processes sharing an output folder never train the same run twice (``odeplan.run_claim``)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time

from odeplan.run_claim import CLAIM, claim, release

HOST = socket.gethostname()


def a_process(seconds: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", f"import time; time.sleep({seconds})"])


def test_a_free_run_is_claimed_and_released(tmp_path):
    run, done = tmp_path / "odeworld-s0", tmp_path / "odeworld-s0" / "scores.json"
    assert claim(run, done, poll_s=0.01)
    assert (run / CLAIM).read_text().split() == [str(os.getpid()), HOST]
    assert claim(run, done, poll_s=0.01)  # a second call of the same process holds it already
    release(run)
    assert not (run / CLAIM).exists()


def test_a_claim_left_by_a_dead_process_is_taken_over(tmp_path):
    gone = a_process(0)
    gone.wait()
    run = tmp_path / "r"
    run.mkdir()
    (run / CLAIM).write_text(f"{gone.pid} {HOST}\n")
    assert claim(run, run / "scores.json", poll_s=0.01)
    assert (run / CLAIM).read_text().split()[0] == str(os.getpid())


def test_a_run_another_live_process_trains_is_waited_for_and_read_not_trained(tmp_path):
    other = a_process(30)
    try:
        run, done = tmp_path / "r", tmp_path / "r" / "scores.json"
        run.mkdir()
        (run / CLAIM).write_text(f"{other.pid} {HOST}\n")
        threading.Timer(0.3, lambda: done.write_text("{}")).start()  # the other process finishes
        said: list[str] = []
        start = time.monotonic()
        assert not claim(run, done, poll_s=0.02, say=said.append)
        assert 0.25 < time.monotonic() - start < 10
        assert len(said) == 1 and f"process {other.pid}" in said[0] and CLAIM in said[0]
        assert (run / CLAIM).read_text().split()[0] == str(other.pid)  # its claim is left alone
    finally:
        other.kill()
        other.wait()


def test_a_run_whose_trainer_dies_before_its_scores_is_taken_over(tmp_path):
    other = a_process(30)
    run = tmp_path / "r"
    run.mkdir()
    (run / CLAIM).write_text(f"{other.pid} {HOST}\n")

    def die() -> None:
        other.kill()
        other.wait()

    threading.Timer(0.3, die).start()
    assert claim(run, run / "scores.json", poll_s=0.02, say=lambda _: None)
    assert (run / CLAIM).read_text().split()[0] == str(os.getpid())
