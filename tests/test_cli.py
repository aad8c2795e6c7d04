"""The command line, run as a user runs it (a real subprocess of the installed console script)."""

import subprocess
import sys

import tmcl.envs


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tmcl.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_envs_table_lists_every_env_with_its_sets():
    out = run_cli("envs")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].split()[:5] == ["env", "gym", "id", "obs", "act"]
    for spec in tmcl.envs.SPECS.values():
        row = next(line for line in lines if line.startswith(spec.slug + " "))
        assert spec.gym_id in row
        assert f" {spec.obs_dim} " in row and f" {spec.episode_len} " in row
        assert "{" + ", ".join(f"{v:g}" for v in spec.train_params) + "}" in row
        for group in spec.test_groups:
            assert "{" + ", ".join(f"{v:g}" for v in group) + "}" in row


def test_unknown_command_fails_with_usage():
    out = run_cli("nonsense")
    assert out.returncode == 2
    assert "invalid choice" in out.stderr
