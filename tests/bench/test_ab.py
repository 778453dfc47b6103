"""`kites bench ab`: this tree against another commit, each built in its own tree, timed interleaved."""

from __future__ import annotations

import json
import subprocess

from piece.cli import main
from tests.rig import ROOT


def _worktrees() -> set[str]:
    out = subprocess.run(["git", "-C", str(ROOT), "worktree", "list", "--porcelain"], capture_output=True, text=True)
    return {line.split(" ", 1)[1] for line in out.stdout.splitlines() if line.startswith("worktree ")}


def test_ab_times_both_trees_alternately_and_removes_its_worktree(tmp_path):
    before = _worktrees()
    out = tmp_path / "ab.json"
    args = ["bench", "ab", "--against", "HEAD", "--kites", "2", "--rounds", "2", "--seconds", "0.2", "--json", str(out)]
    assert main(args) == 0
    result = json.loads(out.read_text())
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    assert result["against_commit"] == head.strip() and result["kites"] == 2 and result["threads"] == 1
    assert [r["order"] for r in result["rows"]] == ["old-new", "new-old"]  # the order alternates
    for r in result["rows"]:
        assert r["old"] > 0 and r["new"] > 0 and r["ratio"] == r["new"] / r["old"]
    assert result["median_ratio"] > 0 and result["cpu"]
    assert _worktrees() == before  # the temporary worktree is gone


def test_ab_names_a_commit_it_cannot_check_out(capsys):
    assert main(["bench", "ab", "--against", "no-such-ref-anywhere", "--rounds", "1"]) == 1
    assert "git worktree add no-such-ref-anywhere" in capsys.readouterr().out


def test_ab_refuses_a_flock_without_kites(capsys):
    assert main(["bench", "ab", "--kites", "0"]) == 2
    assert "--kites: must be >= 1, got 0" in capsys.readouterr().err
