"""Bad input, as a new user types it: every case exits 2 with one line naming the problem, before Ray
starts, leaving no MLflow store, run directory or output directory and no process behind.

The cases run through ``tmcl_cli.main`` in this process (the command's whole code path, ~0.1 s a case
instead of ~3 s of imports in a subprocess); Ray's ``init`` is a tripwire that fails the case if a
refusal comes too late. ``test_a_refusal_is_the_same_in_a_real_process`` runs a few as real commands.
docs/developing.md has this table; ``test_the_table_in_the_docs_is_this_one`` keeps the two alike.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import psutil
import pytest

from runs import tmcl

SMOKE = ["train", "--env", "pendulum", "--preset", "smoke", "--no-progress"]
CONFIG = "env: pendulum\nmethod: tmcl\npreset: smoke\nseed: 0\n"


def _run_dir(meta: str | None = None, config: str = CONFIG):
    def setup(d: Path) -> None:
        (d / "run").mkdir()
        (d / "run" / "config.yaml").write_text(config)
        (d / "run" / "run.json").write_text(meta if meta is not None else json.dumps(
            {"tracking_uri": f"sqlite:///{d / 'elsewhere.db'}", "experiment": "tmcl", "run_id": "0" * 32}))
    return setup


def _file(name: str, text: str = "x"):
    return lambda d: (d / name).write_text(text)


def _fifo(name: str):
    import os

    return lambda d: os.mkfifo(d / name)


def _in_folder(name: str, setup):
    def made(d: Path) -> None:
        (d / name).mkdir()
        setup(d / name)
    return made


def _own_files(d: Path) -> None:
    (d / "mine").mkdir()
    (d / "mine" / "config.yaml").write_text("a user's own config: not a run's\n")


def _deleted_experiment(d: Path) -> None:
    import logging

    import mlflow

    logging.getLogger("mlflow").setLevel(logging.WARNING)  # the store's creation says nothing on stderr
    c = mlflow.MlflowClient(f"sqlite:///{d / 'm.db'}")
    c.delete_experiment(c.create_experiment("gone"))
    c._tracking_client.store.engine.dispose()  # no connection left open over the case


def _world_writable_sweep(d: Path) -> None:
    (d / "sweep").mkdir()
    (d / "sweep" / "tuner.pkl").write_text("x")
    (d / "sweep" / "tuner.pkl").chmod(0o666)


def _group_writable_link_target(d: Path) -> None:
    (d / "sweep").mkdir()
    (d / "elsewhere.pkl").write_text("x")
    (d / "elsewhere.pkl").chmod(0o664)
    (d / "sweep" / "tuner.pkl").symlink_to(d / "elsewhere.pkl")


# (what, the command's arguments, environment, setup, the message it must print)
CASES = [
    # configuration values
    ("unknown env", ["train", "--env", "pendulm"], {}, None, "unknown env 'pendulm': use one of cartpole_swingup, pendulum"),
    ("unknown method", [*SMOKE, "--method", "tmlc"], {}, None, "unknown method 'tmlc': use one of tmcl, pets"),
    ("unknown preset", ["train", "--env", "pendulum", "--preset", "huge"], {}, None,
     "unknown preset 'huge': use one of paper, paper-text, converge, cpu, quick, smoke"),
    ("unknown key", [*SMOKE, "--set", "model.num_head=2"], {}, None,
     "unknown config key 'model.num_head'. Did you mean model.num_heads"),
    ("not key=value", [*SMOKE, "--set", "plan.horizon"], {}, None, "is not of the form key=value"),
    ("below the range", [*SMOKE, "--set", "model.num_heads=0"], {}, None,
     "model.num_heads: Input should be greater than or equal to 1 (got 0)"),
    ("above the range", [*SMOKE, "--set", "model.num_heads=1000000"], {}, None,
     "model.num_heads: Input should be less than or equal to 64 (got 1000000)"),
    ("a float for an integer", [*SMOKE, "--set", "plan.horizon=1e9"], {}, None,
     "plan.horizon: Input should be a valid integer (got 1000000000.0)"),
    ("a date for an integer", [*SMOKE, "--set", "run.iterations=2024-02-30"], {}, None,
     "run.iterations: Input should be a valid integer (got '2024-02-30')"),
    ("a time for an integer", [*SMOKE, "--set", "run.iterations=1:30"], {}, None,
     "run.iterations: Input should be a valid integer (got '1:30')"),
    ("a boolean tag on a word", [*SMOKE, "--set", "train.lr=!!bool maybe"], {}, None,
     "--set train.lr: cannot parse the value '!!bool maybe'"),
    ("an integer of 5000 digits", [*SMOKE, "--set", "run.iterations=" + "9" * 5000], {}, None,
     "--set run.iterations: cannot parse the value"),
    ("a Python object", [*SMOKE, "--set", "run.iterations=!!python/object/apply:os.system [true]"], {}, None,
     "could not determine a constructor for the tag"),
    ("a huge iteration count", [*SMOKE, "--set", "run.iterations=100000000"], {}, None,
     "run.iterations: Input should be less than or equal to"),
    ("a bool for an integer", [*SMOKE, "--set", "plan.horizon=true"], {}, None,
     "plan.horizon: Input should be a valid integer (got True)"),
    ("a string for an integer", [*SMOKE, "--set", "plan.horizon='5'"], {}, None,
     "plan.horizon: Input should be a valid integer (got '5')"),
    ("a word for an integer", [*SMOKE, "--set", "train.segment_len=ten"], {}, None,
     "train.segment_len: Input should be a valid integer"),
    ("an infinite learning rate", [*SMOKE, "--set", "train.lr=.inf"], {}, None,
     "train.lr: Input should be a finite number (got inf)"),
    ("NaN", [*SMOKE, "--set", "train.lr=nan"], {}, None, "train.lr: Input should be a valid number"),
    ("an infinite variance", [*SMOKE, "--set", "plan.init_var=.inf"], {}, None,
     "plan.init_var: Input should be a finite number (got inf)"),
    ("an infinite GPU share", [*SMOKE, "--set", "run.worker_gpus=.inf"], {}, None,
     "run.worker_gpus: Input should be a finite number (got inf)"),
    ("an unknown device", [*SMOKE, "--set", "run.device=tpu"], {}, None,
     "run.device: Input should be 'auto', 'cpu' or 'cuda' (got 'tpu')"),
    ("an unknown dtype", [*SMOKE, "--set", "plan.dtype=float16"], {}, None,
     "plan.dtype: Input should be 'float32' or 'bfloat16' (got 'float16')"),
    ("no rollout worker", [*SMOKE, "--set", "run.num_workers=0"], {}, None,
     "run.num_workers: Input should be greater than or equal to 1 (got 0)"),
    ("a CPU share too small for Ray", [*SMOKE, "--set", "run.worker_cpus=0.00001"], {}, None,
     "run.worker_cpus: Input should be greater than or equal to 0.01 (got 1e-05)"),
    ("a GPU share too small for Ray", [*SMOKE, "--set", "run.learner_gpus=0.00001"], {}, None,
     "run.learner_gpus=1e-05: give 0 (no GPU) or a share of at least 0.01"),
    ("a chunk timeout under a second", [*SMOKE, "--set", "run.chunk_timeout_s=0.001"], {}, None,
     "run.chunk_timeout_s: Input should be greater than or equal to 1 (got 0.001)"),
    ("a network of 100 layers", [*SMOKE, "--set", "model.hidden_sizes=[" + ",".join(["8"] * 100) + "]"], {}, None,
     "model.hidden_sizes: Tuple should have at most 64 items after validation, not 100"),
    ("a seed beyond 2^32", [*SMOKE, "--seed", "18446744073709551616"], {}, None,
     "seed=18446744073709551616 must be an integer in [0, 4294967295]"),
    ("a negative seed", [*SMOKE, "--seed", "-1"], {}, None, "seed=-1 must be an integer in [0, 4294967295]"),
    ("a key the method defines", [*SMOKE, "--method", "pets", "--set", "model.num_heads=3"], {}, None,
     "contradicts method 'pets'"),
    ("a section the method does not read", [*SMOKE, "--method", "pearl", "--set", "plan.horizon=5"], {}, None,
     "--set plan.horizon: method 'pearl' (pearl family) does not read the section plan"),
    ("method as a key", [*SMOKE, "--set", "method=pets"], {}, None, "method is not a config override; use --method pets"),
    ("env as a key", [*SMOKE, "--set", "env=nosuch"], {}, None, "env is not a config override; use --env nosuch"),
    # tracking
    ("an unsupported scheme", [*SMOKE, "--tracking-uri", "ftp://x"], {}, None,
     "--tracking-uri ftp://x: the scheme ftp:// is not supported; use one of http://, https://"),
    ("a URI that does not parse", [*SMOKE, "--tracking-uri", "http://[::1"], {}, None,
     "--tracking-uri http://***: not a valid URI (Invalid IPv6 URL)"),
    ("a port that is no number", [*SMOKE, "--tracking-uri", "http://alice:s3cretPW@h:x5000"], {}, None,
     "--tracking-uri http://alice:***@h:x5000: not a valid URI (Port could not be cast"),
    ("a password in a URI's query", [*SMOKE, "--tracking-uri", "postgresql://a@127.0.0.1:1/m?password=s3cretPW"],
     {}, None, "postgresql://a@127.0.0.1:1/m?password=***"),
    ("no server there", [*SMOKE, "--tracking-uri", "http://127.0.0.1:9"], {}, None,
     "cannot reach the MLflow tracking server at http://127.0.0.1:9"),
    ("a password in an HTTP URI", [*SMOKE, "--tracking-uri", "http://alice:s3cretPW@127.0.0.1:1"], {}, None,
     "cannot reach the MLflow tracking server at http://alice:***@127.0.0.1:1 ("),
    ("no database there", [*SMOKE, "--tracking-uri", "postgresql://alice:pw0rd@127.0.0.1:1/mlflow"], {}, None,
     "no postgresql server answers at 127.0.0.1:1 for the tracking store postgresql://alice:***@127.0.0.1:1/mlflow"),
    ("no MySQL there", [*SMOKE, "--tracking-uri", "mysql+pymysql://127.0.0.1:1/mlflow"], {}, None,
     "no mysql server answers at 127.0.0.1:1"),
    ("a store in a directory that cannot exist", [*SMOKE, "--tracking-uri", "sqlite:////proc/nope/m.db"], {}, None,
     "cannot write the MLflow store sqlite:////proc/nope/m.db: /proc/nope is not a writable directory"),
    ("a store in a directory that takes no file", [*SMOKE, "--tracking-uri", "sqlite:////proc/x.db"], {}, None,
     "cannot write the MLflow store sqlite:////proc/x.db: /proc takes no new file"),
    ("a sweep's store in a directory that takes no file", ["sweep", "ablate-heads", "--env", "pendulum", "--preset",
                                                           "smoke", "--tracking-uri", "sqlite:////proc/x.db"], {}, None,
     "cannot write the MLflow store sqlite:////proc/x.db: /proc takes no new file"),
    ("a store whose lock cannot be opened", [*SMOKE, "--tracking-uri", "sqlite:///m.db"], {},
     lambda d: (d / "m.db.tmcl-init.lock").mkdir(),
     "m.db.tmcl-init.lock cannot be opened for writing (Is a directory): pick a --tracking-uri in a directory you can "
     "write, or make it writable"),
    ("a text file as the SQLite store", [*SMOKE, "--tracking-uri", "sqlite:///notes.txt"], {},
     _file("notes.txt", "my notes\n"), "notes.txt is not a SQLite database ("),
    ("a FIFO as the SQLite store", [*SMOKE, "--tracking-uri", "sqlite:///pipe.db"], {}, _fifo("pipe.db"),
     "pipe.db is a FIFO: a SQLite store is a database file"),
    ("a deleted experiment", [*SMOKE, "--tracking-uri", "sqlite:///m.db", "--experiment", "gone"], {},
     _deleted_experiment, "the MLflow experiment 'gone' is deleted (in MLflow's trash): restore it"),
    ("a file store", [*SMOKE, "--tracking-uri", "file:///tmp/tmcl-no-file-store"], {"MLFLOW_ALLOW_FILE_STORE": ""},
     None, "is a file store, which MLflow 3 refuses by default"),
    ("an empty experiment name", [*SMOKE, "--experiment", ""], {}, None, "--experiment '': Invalid experiment name"),
    ("a model name MLflow refuses", [*SMOKE, "--register-model", "team/model"], {}, None,
     "--register-model 'team/model': Invalid model name 'team/model'. Names cannot contain '/' or ':'"),
    # output paths
    ("a run dir under /proc", [*SMOKE, "--run-dir", "/proc/nope/run"], {}, None,
     "cannot create the run directory /proc/nope/run: No such file or directory"),
    ("a run dir under a file", [*SMOKE, "--run-dir", "a-file/run"], {}, _file("a-file"),
     "cannot create the run directory a-file/run: Not a directory"),
    ("a run dir that holds a run", [*SMOKE, "--run-dir", "run"], {}, _run_dir(), "run already holds a run"),
    ("a run dir holding a user's own files", [*SMOKE, "--run-dir", "mine"], {}, _own_files,
     "mine holds files that are not a tmcl run (config.yaml): pick an empty or new --run-dir"),
    ("a run dir in /sys", [*SMOKE, "--run-dir", "/sys/kernel"], {}, None,
     "/sys/kernel holds files that are not a tmcl run"),
    ("a run dir inside a finished run's", [*SMOKE, "--run-dir", "run/sub"], {}, _run_dir(),
     "--run-dir run/sub is inside the run directory"),
    ("a run dir inside a sweep's directory", [*SMOKE, "--run-dir", "sweep/run"], {},
     _in_folder("sweep", _file("tmcl_sweep.json", "{}")), "--run-dir sweep/run is inside the sweep directory"),
    ("a run dir in a sweeps' storage path", [*SMOKE, "--run-dir", "tune/new/run"], {},
     _in_folder("tune", _in_folder("sweep-1", _file("tmcl_sweep.json", "{}"))),
     "a sweeps' storage path (its sweep sweep-1 holds tmcl_sweep.json): pick a --run-dir outside it"),
    ("an experiment name with a newline", [*SMOKE, "--experiment", "a\nb"], {}, None,
     "--experiment 'a\\nb': holds a control character ('\\n'): give a name of printable characters"),
    ("an experiment name with an escape", [*SMOKE, "--experiment", "a\x1b[2Jb"], {}, None,
     "holds a control character ('\\x1b')"),
    ("a sweep's experiment name with a tab", ["sweep", "ablate-heads", "--env", "pendulum", "--preset", "smoke",
                                              "--experiment", "a\tb"], {}, None,
     "--experiment 'a\\tb': holds a control character ('\\t')"),
    ("a report --out that takes no file", ["report", "--experiment", "x", "--out", "/sys/kernel"], {}, None,
     "cannot write in the output directory /sys/kernel"),
    ("a cache that cannot be made", SMOKE, {"TMCL_CACHE_DIR": "/proc/nope/cache"}, None,
     "cannot create the reference cache /proc/nope/cache/references: No such file or directory"),
    ("a report --out under /proc", ["report", "--experiment", "x", "--out", "/proc/nope"], {}, None,
     "cannot create the output directory /proc/nope: No such file or directory; pick another --out"),
    ("a report --out under a file", ["report", "--experiment", "x", "--out", "a-file/x"], {}, _file("a-file"),
     "cannot create the output directory a-file/x: Not a directory"),
    ("a report of a store that is not there", ["report", "--experiment", "x", "--out", "rep"], {}, None,
     "no MLflow store at"),
    ("a report --out with a link where it writes", ["report", "--experiment", "x", "--out", "rep"], {},
     _in_folder("rep", lambda d: (d / "report.html").symlink_to("../victim.txt")),
     "--out rep: report.html is a symbolic link (to ../victim.txt); a report writes only its own files"),
    ("a report --out holding a file no report wrote", ["report", "--experiment", "x", "--out", "rep"], {},
     _in_folder("rep", _file("results.md")),
     "--out rep: it holds results.md, which no report of this tool wrote there (none in .tmcl-report.json)"),
    ("a storage path under /proc", ["sweep", "ablate-heads", "--env", "pendulum", "--preset", "smoke",
                                    "--storage-path", "/proc/nope"], {}, None,
     "cannot create the sweep's storage path /proc/nope: No such file or directory; pick another --storage-path"),
    # the environment
    ("a malformed fault", SMOKE, {"TMCL_FAULT": "nowhere:1"}, None,
     "TMCL_FAULT='nowhere:1': expected <point>:<iteration>[:<action>]"),
    ("no Ray cluster at RAY_ADDRESS", SMOKE, {"RAY_ADDRESS": "127.0.0.1:1"}, None,
     "no Ray cluster answers at RAY_ADDRESS=127.0.0.1:1"),
    ("no Ray client server at a ray:// RAY_ADDRESS", SMOKE, {"RAY_ADDRESS": "ray://127.0.0.1:1"}, None,
     "no Ray cluster answers at RAY_ADDRESS=ray://127.0.0.1:1"),
    ("an actor start timeout that is no number", SMOKE, {"TMCL_ACTOR_START_TIMEOUT": "abc"}, None,
     "TMCL_ACTOR_START_TIMEOUT='abc': give seconds between 1 and 604800"),
    ("a resource wait that is no number", SMOKE, {"TMCL_RESOURCE_WAIT_S": "soon"}, None,
     "TMCL_RESOURCE_WAIT_S='soon': give seconds between 0 and 604800"),
    # resume
    ("resume of nothing", ["resume", "nowhere"], {}, None, "nowhere is not a run directory (no run.json / config.yaml)"),
    ("resume of a file", ["resume", "a-file"], {}, _file("a-file"), "a-file is not a run directory"),
    ("resume with run.json not JSON", ["resume", "run"], {}, _run_dir("{not json"),
     "run.json cannot be read (JSONDecodeError"),
    ("resume with run.json lacking its run", ["resume", "run"], {}, _run_dir('{"tracking_uri": "sqlite:///x.db"}'),
     "run.json lacks experiment, run_id"),
    ("resume with config.yaml not YAML", ["resume", "run"], {}, _run_dir(config=": ["),
     "config.yaml cannot be read (ParserError)"),
    ("resume with config.yaml out of range", ["resume", "run"], {},
     _run_dir(config=CONFIG + "plan:\n  horizon: 0\n"),
     "config.yaml is not a valid configuration (invalid configuration: plan.horizon: Input should be greater"),
    ("resume of a run whose store is gone", ["resume", "run"], {}, _run_dir(),
     "elsewhere.db, which does not exist: restore that file"),
    # sweeps
    ("unknown sweep", ["sweep", "nope", "--env", "pendulum"], {}, None, "unknown sweep 'nope'"),
    ("no sweep named", ["sweep", "ablate-heads"], {}, None, "give a sweep name and --env"),
    ("a key the sweep sweeps", ["sweep", "ablate-heads", "--env", "pendulum", "--set", "model.num_heads=2"], {}, None,
     "sweeps that key itself"),
    ("an unknown env in a sweep", ["sweep", "ablate-heads", "--env", "pendulum,moon"], {}, None, "unknown env 'moon'"),
    ("no seeds", ["sweep", "compare", "--env", "pendulum", "--seeds", "0"], {}, None, "--seeds=0 must be >= 1"),
    ("too many seeds", ["sweep", "compare", "--env", "pendulum", "--seeds", "100000"], {}, None,
     "--seeds=100000 must be >= 1 and at most 1000"),
    ("an env twice", ["sweep", "compare", "--env", "pendulum,hopper,pendulum"], {}, None,
     "--env pendulum,hopper,pendulum: pendulum given more than once; give each env once"),
    ("a storage path that takes no file", ["sweep", "ablate-heads", "--env", "pendulum", "--preset", "smoke",
                                           "--storage-path", "/sys/kernel"], {}, None,
     "cannot write in the sweep's storage path /sys/kernel"),
    ("a negative --max-concurrent", ["sweep", "ablate-heads", "--env", "pendulum", "--max-concurrent", "-1"], {}, None,
     "--max-concurrent=-1 must be >= 1"),
    ("an unknown variant", ["sweep", "ablate-heads", "--env", "pendulum", "--only", "tmcl-H7"], {}, None,
     "--only tmcl-H7: sweep 'ablate-heads' has no such variant (its variants: tmcl-H2"),
    ("resume of a directory that is no sweep", ["sweep", "--resume", "a-file"], {}, _file("a-file"),
     "is not a sweep directory that can be resumed"),
    ("resume of a sweep others can write", ["sweep", "--resume", "sweep"], {}, _world_writable_sweep,
     "tuner.pkl is writable by every user"),
    ("resume of a sweep linked to a file its group can write", ["sweep", "--resume", "sweep"], {},
     _group_writable_link_target, "elsewhere.pkl is writable by its group (mode -rw-rw-r--)"),
]


@pytest.fixture
def no_ray(monkeypatch):
    """Ray's start as a tripwire: a case whose refusal comes after it fails."""
    import ray

    def started(*args, **kwargs):
        raise AssertionError("Ray started: the refusal came too late")

    monkeypatch.setattr(ray, "init", started)


@pytest.mark.parametrize("what, args, env, setup, message", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_refused_before_anything_starts(what, args, env, setup, message, tmp_path, monkeypatch,
                                                     capsys, no_ray):
    from tmcl_cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TMCL_CACHE_DIR", str(tmp_path / "cache"))
    for k in ("RAY_ADDRESS", "TMCL_FAULT", "MLFLOW_TRACKING_URI", "TMCL_ACTOR_START_TIMEOUT", "TMCL_RESOURCE_WAIT_S"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    if setup is not None:
        setup(tmp_path)
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    children = {p.pid for p in psutil.Process().children(recursive=True)}
    try:
        code = main(args)
    except SystemExit as e:  # argparse
        code = e.code
    out, err = capsys.readouterr()
    assert code == 2, (what, out[-2000:], err[-2000:])
    assert message in err, (what, err)
    assert len(err.strip().splitlines()) == 1 or err.startswith("usage:"), err
    assert "Traceback" not in err and "s3cretPW" not in out + err and "pw0rd" not in out + err
    # nothing created: no MLflow store, run or output directory, cache, and no process left
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before, what
    assert {p.pid for p in psutil.Process().children(recursive=True)} <= children


def test_there_are_at_least_40():
    assert len(CASES) >= 40 and len({c[0] for c in CASES}) == len(CASES)


def test_a_sweep_directory_is_known_by_the_sweeps_own_state_file():
    from sweeps.runner import STATE_FILE
    from workers.runtime.commands import SWEEP_STATE_FILES

    assert STATE_FILE in SWEEP_STATE_FILES


def test_the_table_in_the_docs_is_this_one():
    text = (Path(__file__).parents[1] / "docs" / "developing.md").read_text()
    rows = re.findall(r"^\| (.+?) \| `(.+?)` \|", text, re.M)
    assert [r[0] for r in rows] == [c[0] for c in CASES]
    assert [r[1] for r in rows] == [table_command(c) for c in CASES]


def table_command(case) -> str:
    _, args, env, _, _ = case

    def shown(a: str) -> str:  # an argument of thousands of characters, shortened in the table
        if any(ord(c) < 0x20 or ord(c) == 0x7F for c in a):  # control characters as the shell's $'...' writes them
            return "$'" + a.encode("unicode_escape").decode("ascii") + "'"
        return a if len(a) <= 80 else f"{a[:30]}...({len(a)} characters)"

    return " ".join([*(f"{k}={v}" for k, v in env.items()), "tmcl", *(shown(a) if a else "''" for a in args)])


@pytest.mark.parametrize("args", [
    ["--env", "pendulm"],
    ["--env", "pendulum", "--tracking-uri", "postgresql://alice:pw0rd@127.0.0.1:1/mlflow"],
    ["--env", "pendulum", "--tracking-uri", "sqlite:////proc/x.db"],  # refused in seconds, no run dir left
])
@pytest.mark.runtime  # a real `tmcl train`, refused before Ray starts (seconds)
def test_a_refusal_is_the_same_in_a_real_process(tmp_path, args):
    out = tmcl("train", *args, "--run-dir", "run", cwd=tmp_path, timeout=60)
    assert out.returncode == 2, out.stderr[-2000:]
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
    assert "Ray" not in out.stdout + out.stderr and "pw0rd" not in out.stdout + out.stderr
    assert not list(tmp_path.iterdir())


if __name__ == "__main__":  # `python tests/test_bad_inputs.py`: the docs' table, regenerated
    print("| input | command | the one line it prints (excerpt) |\n|---|---|---|")
    for c in CASES:
        print(f"| {c[0]} | `{table_command(c)}` | {c[4].replace('|', '/')} |")
