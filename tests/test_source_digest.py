"""Resume knows the source it runs (issue 48, item 1): every run records a digest of the files of the packages it
imports, whatever git says of them; a resume with other source is refused naming the files that changed, and
``--allow-code-change`` tags the run with both digests. The real thing: a copy of the source, edited between a
kill and the resume, on the same commit."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import mlflow
import pytest
import torch

from workers.infra import provenance

from runs import tmcl

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ("--env", "pendulum", "--method", "tmcl", "--preset", "smoke", "--no-progress")


def test_the_digest_covers_every_file_of_the_imported_packages_and_names_what_changed():
    files = provenance.source_files()
    assert {k.split("/")[0] for k in files} == set(provenance.PACKAGES)
    assert "tmcl/planning/noise.py" in files and "workers/infra/provenance.py" in files
    assert not any("__pycache__" in k or k.endswith(".pyc") for k in files)
    edited = {**files, "tmcl/planning/noise.py": "0" * 64, "tmcl/new.py": "1" * 64}
    del edited["sweeps/runner.py"]
    assert provenance.source_digest(edited) != provenance.source_digest(files)
    assert provenance.source_digest(dict(reversed(list(files.items())))) == provenance.source_digest(files)
    assert provenance.source_changes(files, edited) == ("changed tmcl/planning/noise.py; added tmcl/new.py; "
                                                        "removed sweeps/runner.py")
    saved = {**provenance.code_identity(), "source": "f" * 64, "files": {**files, "tmcl/collect.py": "0" * 64}}
    assert provenance.code_changes(saved) == [f"source ffffffffffff -> {provenance.source_digest()[:12]} "
                                              "(changed tmcl/collect.py)"]
    assert provenance.code_changes(provenance.code_identity()) == []
    # a checkpoint written before checkpoints recorded the source: its commit and versions alone are compared
    old = {k: v for k, v in provenance.code_identity().items() if k not in ("source", "files")}
    assert provenance.code_changes(old) == []


@pytest.mark.slow  # three runs, each starting Ray of its own (the copy's source must reach the actors): ~4 min
@pytest.mark.runtime
def test_a_resume_with_edited_source_on_the_same_commit_is_refused_and_allowed_only_when_asked(tmp_path):
    # a copy of the five packages, not a git checkout (so no commit either side): only the source can tell
    src = tmp_path / "src"
    shutil.copytree(ROOT / "platform" / "tmcl", src / "platform" / "tmcl", ignore=shutil.ignore_patterns("__pycache__"))
    for pkg in ("workers", "sweeps", "dashboards", "tmcl_cli"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    env = {"PYTHONPATH": f"{src / 'platform'}:{src}", "TMCL_FAULT": "after_checkpoint:0:kill"}
    work = tmp_path / "work"
    work.mkdir()
    out = tmcl("train", *SMOKE, "--run-dir", "run", cwd=work, env=env)
    assert out.returncode != 0 and (work / "run" / "checkpoints" / "latest.pt").is_file(), out.stderr[-3000:]
    meta = json.loads((work / "run" / "run.json").read_text())
    digest = meta["source_digest"]
    assert meta["tags"][provenance.SOURCE_TAG] == digest
    code = torch.load(work / "run" / "checkpoints" / "latest.pt", weights_only=True)["code"]
    assert code["source"] == digest and code["files"]["tmcl/planning/noise.py"]

    noise = src / "platform" / "tmcl" / "planning" / "noise.py"
    text = noise.read_text()
    assert "_TRUNC" in text
    noise.write_text(text + "\n_EDITED_AFTER_THE_KILL = True\n")
    env.pop("TMCL_FAULT")
    out = tmcl("resume", "run", "--no-progress", cwd=work, env=env)
    assert out.returncode == 2, out.stderr[-3000:]
    line = out.stderr.strip().splitlines()[-1]
    assert "made by other code than this" in line and "changed tmcl/planning/noise.py" in line, out.stderr
    assert "Traceback" not in out.stderr

    out = tmcl("resume", "run", "--no-progress", "--allow-code-change", cwd=work, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    client = mlflow.MlflowClient(f"sqlite:///{work / 'mlflow.db'}")
    run = client.get_run(meta["run_id"])
    assert run.info.status == "FINISHED"
    after = run.data.tags["tmcl.resumed_sources"]
    assert after.startswith(f"{digest} -> ") and after.split(" -> ")[1] != digest
