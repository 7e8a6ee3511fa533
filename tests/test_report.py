"""`follower experiments report`: docs/results.md from real experiment outputs, with their commands."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from follower.cli import main
from follower.experiments.report import ReportError, report
from follower.learn.toydata import write_toy_dataset

POLICIES = Path(__file__).resolve().parents[1] / "policies"


@pytest.fixture(scope="module")
def r2_out(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    data = write_toy_dataset(root / "toy.h5", sessions=2, frames=12, test=1)
    out = root / "r2"
    assert main(["experiments", "r2", "--data", str(data), "--policies", str(POLICIES / "a1"), "--out", str(out)]) == 0
    return out


def test_the_page_shows_each_table_its_command_its_figures_and_the_paper(r2_out, tmp_path):
    notes = tmp_path / "notes.md"
    notes.write_text("What these figures mean, in a person's words.")
    page = tmp_path / "docs" / "results.md"
    (tmp_path / "docs").mkdir()
    assert main(["experiments", "report", "--r2", str(r2_out), "--notes", str(notes), "--out", str(page)]) == 0
    text = page.read_text()
    assert (r2_out / "command.txt").read_text().startswith("follower experiments r2 --data ")
    assert (r2_out / "command.txt").read_text().strip() in text
    assert (r2_out / "r2.md").read_text().strip() in text
    assert "in a person's words" in text and "The paper" in text and "0.59" in text
    assert (tmp_path / "docs" / "img" / "results" / "r2-r2.png").is_file()
    assert "](img/results/r2-r2.png)" in text
    # an existing page is replaced only with --force
    assert main(["experiments", "report", "--r2", str(r2_out), "--out", str(page)]) == 2
    assert main(["experiments", "report", "--r2", str(r2_out), "--out", str(page), "--force"]) == 0


def test_a_partial_sweep_says_how_far_it_came_and_a_wrong_folder_is_refused(tmp_path):
    sweep = tmp_path / "sweep"
    (sweep / "T00128" / "r00").mkdir(parents=True)
    (sweep / "sweep.json").write_text(json.dumps({"identity": {}, "sizes": [128, 512], "replicas": [3, 2]}))
    (sweep / "T00128" / "r00" / "result.json").write_text("{}")
    (sweep / "sweep.md").write_text("| T | approach |\n| --- | --- |")
    text = report({"sweep": sweep}, tmp_path / "results.md").read_text()
    assert "partial: 1 of 5 replicas finished" in text and "T = 128: 1/3, T = 512: 0/2" in text
    assert "no command.txt" in text  # a folder made before commands were recorded says so
    # The paper preset's sweep has a section of its own, after the quick one, with its own progress.
    (sweep / "r2_vs_size.png").write_bytes(b"png")
    text = report({"sweep_paper": sweep, "sweep": sweep}, tmp_path / "results.md").read_text()
    quick, paper = text.index("## R² versus training-set size (the"), text.index("the paper's preset")
    assert quick < paper and text.count("partial: 1 of 5 replicas finished") == 2
    assert (tmp_path / "img" / "results" / "sweep_paper-r2_vs_size.png").is_file()
    with pytest.raises(ReportError, match="closed_loop.md"):
        report({"closed_loop": tmp_path}, tmp_path / "results.md")
    with pytest.raises(ReportError, match="no experiment folders"):
        report({}, tmp_path / "results.md")
