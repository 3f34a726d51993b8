"""What the README and the shipped manifests say can be checked against the code."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
from pathlib import Path

import pytest

from odeplan.cli.bench import world_model_demos
from odeplan.cli.parser import build_parser

ROOT = Path(__file__).resolve().parent.parent
MANIFESTS = sorted((ROOT / "odeplan" / "checkpoints").glob("*/manifest.json"))


def test_readme_world_model_rows_collect_the_episodes_they_report():
    """A world-model row's command, run as printed, collects the number of episodes the row names."""
    rows = re.findall(r"^\| `(odeplan bench world-model[^`]*)` \((\d+) Push episodes", (ROOT / "README.md").read_text(),
                      re.MULTILINE)  # fmt: skip
    assert rows, "the README's world-model rows moved: update this test"
    for command, episodes in rows:
        args = build_parser().parse_args(shlex.split(command)[1:])
        if args.data is None:  # a row on its own data names the file instead
            assert world_model_demos(args) == int(episodes), command


@pytest.mark.parametrize("manifest", MANIFESTS, ids=lambda p: p.parent.name)
def test_shipped_manifests_record_their_commit_and_commands_that_parse(manifest):
    record = json.loads(manifest.read_text())
    assert re.fullmatch(r"[0-9a-f]{40}", record["commit"]), record.get("commit")
    shallow = subprocess.run(["git", "rev-parse", "--is-shallow-repository"], cwd=ROOT, capture_output=True, text=True)
    if (ROOT / ".git").exists() and shallow.stdout.strip() == "false":  # a full clone has the commit
        found = subprocess.run(["git", "cat-file", "-e", record["commit"] + "^{commit}"], cwd=ROOT, capture_output=True)
        assert found.returncode == 0, f"{manifest}: commit {record['commit']} is not in this repository"
    parser = build_parser()
    for command in record["made_by"]:
        if command.startswith("odeplan "):
            parser.parse_args(shlex.split(command)[1:])  # SystemExit if the command line changed under it
        elif command.startswith("python -c"):
            code = shlex.split(command)[2]
            for module, name in re.findall(r"from (\S+) import (\w+)", code):
                assert hasattr(__import__(module, fromlist=[name]), name), command


@pytest.mark.parametrize("manifest", MANIFESTS, ids=lambda p: p.parent.name)
def test_shipped_manifests_name_the_mode_their_figures_were_measured_with(manifest):
    """``run``, ``demo`` and ``bench robust`` plan with the manifest's mode when none is named,
    so it must be a head the folder holds and the one its report-seed figures used."""
    from sims.core.drivers import checkpoint_mode

    record = json.loads(manifest.read_text())
    assert (manifest.parent / f"idm-{record['mode']}").is_dir(), record["mode"]
    assert f"--mode {record['mode']}" in record["measured"], record["measured"][:200]
    assert checkpoint_mode(manifest.parent) == record["mode"]


def test_a_checkpoint_without_a_manifest_plans_with_velocity_or_its_only_head(tmp_path):
    from odeplan.idm import MODES
    from sims.core.drivers import PLANNER_MODES, checkpoint_mode
    from sims.exceptions import SimConfigError

    assert tuple(m for m in MODES if m != "bc") == PLANNER_MODES  # the planner's heads, kept apart from torch

    (tmp_path / "idm-sequential").mkdir()
    assert checkpoint_mode(tmp_path) == "sequential"
    (tmp_path / "idm-velocity").mkdir()
    assert checkpoint_mode(tmp_path) == "velocity"
    (tmp_path / "manifest.json").write_text(json.dumps({"mode": "sequential"}))
    assert checkpoint_mode(tmp_path) == "sequential"
    (tmp_path / "manifest.json").write_text(json.dumps({"mode": "fast"}))
    with pytest.raises(SimConfigError, match="'fast'"):
        checkpoint_mode(tmp_path)
