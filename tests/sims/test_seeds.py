"""Seeds chosen by where episodes start, and demonstrations collected on exactly those seeds."""

from __future__ import annotations

import numpy as np
import pytest

from odeplan.cli.parser import main
from odeplan.data import EpisodeReader
from sims import registry
from sims.core.seeds import parse_conditions, read_seeds, select_seeds
from sims.exceptions import SimConfigError
from sims.runs import choose_seeds, collect


def test_conditions_parse_and_bad_ones_are_named():
    (a, b) = parse_conditions("object_state[1]<0.225, object_state[-1]>=-2e-3")
    assert (a.key, a.index, a.op, a.value) == ("object_state", 1, "<", 0.225)
    assert (b.index, b.op, b.value) == (-1, ">=", -0.002)
    obs = {"object_state": np.array([0.0, 0.2, 0.0])}
    assert a.holds(obs) and b.holds(obs)
    assert not a.holds({"object_state": np.array([0.0, 0.3])})
    for text in ("object_state<0.2", "object_state[1]=0.2", "object_state[1]<", "[1]<0.2"):
        with pytest.raises(SimConfigError, match=r"KEY\[INDEX\]"):
            parse_conditions(text)
    with pytest.raises(SimConfigError, match=r"no observation 'joint'.*object_state"):
        parse_conditions("joint[0]<1")[0].holds(obs)
    with pytest.raises(SimConfigError, match="3 entries; index 5"):
        parse_conditions("object_state[5]<1")[0].holds(obs)


class _Starts:
    """An environment whose episode ``seed`` starts with its object at x = seed / 100 [m]."""

    def __init__(self) -> None:
        self.looked: list[int] = []

    def start(self, seed: int) -> dict[str, np.ndarray]:
        self.looked.append(seed)
        return {"object_state": np.array([seed / 100.0, 0.0])}


def test_selection_keeps_the_seeds_whose_start_meets_every_condition_and_stops_when_it_has_enough():
    env = _Starts()
    seeds, last = select_seeds(env, parse_conditions("object_state[0]>=0.13,object_state[0]<0.2"), 10, 3, 100, False)
    assert seeds == [13, 14, 15] and last == 15 and env.looked == list(range(10, 16))
    seeds, last = select_seeds(_Starts(), parse_conditions("object_state[0]>5"), 0, 3, 50, False)
    assert seeds == [] and last == 49  # the scan is bounded


def test_collect_plays_the_chosen_seeds_only_and_resumes_after_the_last_recorded(tmp_path):
    where = "object_state[0]>0.5"  # the block starts 0.42-0.55 m out in x; a third of the seeds beyond 0.5
    seeds = choose_seeds("push", where, 10000, 3, 200, tmp_path / "seeds.txt", progress=False)
    assert len(seeds) == 3 and read_seeds(tmp_path / "seeds.txt") == seeds
    env = registry.make_env("push", image_size=0)
    starts = [env.start(s)["object_state"][0] for s in range(10000, seeds[-1] + 1)]
    env.close()
    assert [10000 + i for i, x in enumerate(starts) if x > 0.5] == seeds  # none skipped, none extra
    with pytest.raises(SimConfigError, match="exists"):
        choose_seeds("push", where, 10000, 3, 200, tmp_path / "seeds.txt", progress=False)

    out = tmp_path / "chosen.hdf5"
    assert collect("push", 2, out, image_size=0, progress=False, seeds=seeds)["attempts"] == 2
    summary = collect("push", 3, out, image_size=0, progress=False, seeds=seeds)  # resumed: the third seed only
    assert summary["attempts"] == 1 and summary["episodes"] == 3
    eps = list(EpisodeReader(out).episodes())
    assert [e.seed for e in eps] == seeds and all(e.obs["object_state"][0, 0] > 0.5 for e in eps)
    assert collect("push", 5, out, image_size=0, progress=False, seeds=seeds)["attempts"] == 0  # list spent
    with pytest.raises(SimConfigError, match="strictly increasing"):
        collect("push", 1, tmp_path / "x.hdf5", image_size=0, progress=False, seeds=[3, 3])


def test_the_command_line_writes_a_seed_list_that_collect_reads(tmp_path, capsys):
    path = tmp_path / "s.txt"
    assert main(["seeds", "--task", "push", "--where", "object_state[0]>0.5", "--from", "10000", "--count", "2",
                 "--scan", "200", "--out", str(path), "--quiet"]) == 0  # fmt: skip
    assert "2 seeds of 2" in capsys.readouterr().out
    text = path.read_text()
    assert text.startswith("# push: 2 of seeds 10000-") and "object_state[0]>0.5" in text
    out = tmp_path / "d.hdf5"
    assert main(["collect", "--task", "push", "--episodes", "2", "--seeds-file", str(path), "--image-size", "0",
                 "--out", str(out), "--quiet"]) == 0  # fmt: skip
    assert [e.seed for e in EpisodeReader(out).episodes()] == read_seeds(path)


@pytest.mark.parametrize("task", ["push", "metaworld:door-open-v3", "gym:Pusher-v5"])
def test_start_is_the_first_observation_reset_gives(task):
    if task.startswith("metaworld"):
        pytest.importorskip("metaworld")
    env = registry.make_env(task, image_size=0)
    try:
        for seed in (10000, 10001):
            first = env.start(seed)
            reset = env.reset(seed)
            assert first.keys() == reset.keys()
            for k in first:
                np.testing.assert_array_equal(first[k], reset[k], err_msg=f"{task} {k}")
        assert not np.allclose(env.start(10000)["object_state"], env.start(10001)["object_state"])
    finally:
        env.close()


def test_a_bad_seed_list_is_named_and_a_seed_beside_it_refused(tmp_path, capsys):
    path = tmp_path / "s.txt"
    path.write_text("# chosen\n10002\n10x\n")
    with pytest.raises(SimConfigError, match=r"s.txt:3: a seed is an integer, got '10x'"):
        read_seeds(path)
    with pytest.raises(SimConfigError, match="cannot read the seed list"):
        read_seeds(tmp_path / "missing.txt")
    path.write_text("10002\n")
    argv = ["collect", "--task", "push", "--seeds-file", str(path), "--seed", "5", "--out", str(tmp_path / "x.hdf5")]
    assert main(argv) == 2
    assert "gives the seeds; leave out --seed (got 5)" in capsys.readouterr().err
    assert not (tmp_path / "x.hdf5").exists()
