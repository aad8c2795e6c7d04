"""`tmcl report --out DIR` writes only its own files, never through a link: real reports rebuilt from the CSV
files of docs/results/cpu-study (no store), into real folders with real symbolic links."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from dashboards import output

from runs import refused

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "docs" / "results" / "cpu-study"


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    """The CSV files a report is rebuilt from (those of the committed CPU study)."""
    d = tmp_path_factory.mktemp("src")
    for f in ("history.csv", "runs.csv", "configs.csv", "configs_shared.csv"):
        shutil.copy(STUDY / f, d / f)
    return d


@pytest.fixture(scope="module")
def first(src, tmp_path_factory) -> Path:
    """A report of ``src`` written by this tool into a fresh folder."""
    out = tmp_path_factory.mktemp("first") / "report"
    code, _, err = refused("report", "--from-csv", str(src), "--out", str(out), cwd=src)
    assert code == 0, err
    return out


def report(src: Path, out: Path, *extra: str) -> tuple[int, str]:
    code, _, err = refused("report", "--from-csv", str(src), "--out", str(out), *extra, cwd=src)
    return code, err


def listing(d: Path) -> dict[str, bytes | str]:
    return {p.name: (os.readlink(p) if p.is_symlink() else p.read_bytes()) for p in sorted(d.iterdir())}


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tmcl report: error: --out "), err
    return lines[0]


def test_a_report_records_what_it_wrote_and_leaves_no_temporary_file(first):
    manifest = json.loads((first / output.MANIFEST).read_text())
    names = {p.name for p in first.iterdir()} - {output.MANIFEST}
    assert set(manifest["files"]) == names and {"report.html", "results.md", "unseen_returns.png"} <= names
    assert all(output.sha256(first / n) == manifest["files"][n] for n in names)
    assert all(output.is_report_name(n) for n in names), names
    assert not any(n.endswith(".tmp") for n in names)
    assert oct((first / "results.md").stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@pytest.mark.parametrize("name", ["report.html", "unseen_returns.png", output.MANIFEST])
def test_a_link_where_the_report_writes_is_refused_and_nothing_is_written(src, tmp_path, name):
    """A link at a name every report writes (refused before the runs are read), at one known once the
    report is made (a figure), and at the manifest: the link's target untouched, the folder as it was."""
    victim = tmp_path / "victim.txt"
    victim.write_text("mine")
    out = tmp_path / "out"
    out.mkdir()
    (out / name).symlink_to("../victim.txt")
    before = listing(out)
    code, err = report(src, out)
    assert code == 2
    line = one_line(err)
    assert f"{name} is a symbolic link (to ../victim.txt)" in line and "remove it or pick another --out" in line
    assert victim.read_text() == "mine" and listing(out) == before
    code, err = report(src, out, "--force")  # --force never writes through a link either
    assert code == 2 and victim.read_text() == "mine" and listing(out) == before


def test_a_directory_of_a_reports_name_is_refused(src, tmp_path):
    out = tmp_path / "out"
    (out / "results.md").mkdir(parents=True)
    code, err = report(src, out)
    assert code == 2 and "results.md is a directory" in one_line(err)


def test_files_no_report_wrote_are_refused_unless_forced(src, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.md").write_text("my notes")
    (out / "runs.csv").write_text("my runs")
    (out / "README.md").write_text("about this folder")  # not a report's name: never looked at
    code, err = report(src, out)
    assert code == 2
    line = one_line(err)
    assert "it holds results.md, runs.csv, which no report of this tool wrote there" in line
    assert "--force" in line
    assert (out / "results.md").read_text() == "my notes" and not (out / "report.html").exists()
    code, err = report(src, out, "--force")
    assert code == 0, err
    assert (out / "results.md").read_text() != "my notes" and (out / "README.md").read_text() == "about this folder"
    files = json.loads((out / output.MANIFEST).read_text())["files"]
    assert "results.md" in files and "README.md" not in files


def test_an_earlier_report_is_replaced_and_an_edited_file_is_refused(src, first, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(first, out)
    (out / "README.md").write_text("about this folder")
    code, err = report(src, out)  # the earlier report's files, unchanged: replaced without --force
    assert code == 0, err
    with open(out / "paired.md", "a") as f:
        f.write("\nmy note\n")
    code, err = report(src, out)
    assert code == 2
    line = one_line(err)
    assert "paired.md changed since a report of this tool wrote it there" in line and "--force" in line
    assert (out / "paired.md").read_text().endswith("my note\n")
    code, err = report(src, out, "--force")
    assert code == 0, err
    assert not (out / "paired.md").read_text().endswith("my note\n")
    assert (out / "README.md").read_text() == "about this folder"


def test_an_unreadable_manifest_is_refused_unless_forced(src, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / output.MANIFEST).write_text("{not json")
    code, err = report(src, out)
    assert code == 2 and f"{output.MANIFEST} is not a manifest this tool wrote" in one_line(err)
    code, err = report(src, out, "--force")
    assert code == 0, err
    assert "report.html" in json.loads((out / output.MANIFEST).read_text())["files"]


def test_a_study_folder_written_before_the_manifest_is_regenerated_in_place(tmp_path):
    """docs/results/<study>: written by earlier reports without a manifest, its report.html begins as this
    tool's do; regenerated from its own CSV files into itself without --force, its other report files (the
    context vectors only a store's report draws) recorded too, its README not."""
    study = tmp_path / "cpu-study"
    shutil.copytree(STUDY, study)
    (study / output.MANIFEST).unlink(missing_ok=True)
    code, err = report(study, study)
    assert code == 0, err
    files = json.loads((study / output.MANIFEST).read_text())["files"]
    assert {"report.html", "context_pendulum.csv", "context_pendulum.png", "results.md"} <= set(files)
    assert "README.md" not in files and "cross_eval.py" not in files
    assert (study / "README.md").read_bytes() == (STUDY / "README.md").read_bytes()


def test_a_legacy_looking_folder_without_the_header_is_not_an_earlier_report(src, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.html").write_text("<html><title>my page</title></html>")
    code, err = report(src, out)
    assert code == 2 and "it holds report.html, which no report of this tool wrote there" in one_line(err)


def test_a_fresh_study_folder_with_its_readme_and_criteria_needs_no_force(src, tmp_path):
    """As `make study-attribution` finds docs/results/halfcheetah-attribution: README.md and criteria.yaml."""
    out = tmp_path / "halfcheetah-attribution"
    out.mkdir()
    (out / "README.md").write_text("the study")
    (out / "criteria.yaml").write_text("checks: []\n")
    code, err = report(src, out)
    assert code == 0, err
    assert (out / "README.md").read_text() == "the study" and (out / "criteria.yaml").read_text() == "checks: []\n"
