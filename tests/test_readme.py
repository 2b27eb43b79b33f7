"""The README stays true: its two opening commands (CI runs the test command verbatim), its examples, and an API reference that covers every public name."""

import inspect
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _opening_commands():
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```bash\n(.+?)\n```", text)[:2]


def test_ci_runs_the_readme_test_command():
    main_job, tests = _opening_commands()
    assert "pytest" in tests and "pytest" not in main_job
    assert tests in (ROOT / ".ci" / "run").read_text().splitlines()


def test_readme_main_job_is_a_real_command():
    main_job, _ = _opening_commands()
    command = main_job.split("&&")[-1].split()
    assert command[0] == "aflc-gym"
    from aflc_gym.cli import _COMMANDS

    assert command[1] in _COMMANDS


def _python_blocks():
    return re.findall(r"```python\n(.+?)\n```", (ROOT / "README.md").read_text(), flags=re.S)


@pytest.mark.parametrize("block", _python_blocks(), ids=lambda b: b.splitlines()[0][:40])
def test_readme_examples_run(block, tmp_path):
    run = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_the_api_reference_covers_every_public_name_with_a_docstring():
    import aflc_gym
    import aflc_gym.envs
    import aflc_gym.fit

    api = (ROOT / "docs" / "api.md").read_text()
    listed = set(re.findall(r"^        - (\w+)$", api, flags=re.M))
    assert "::: aflc_gym.fit" in api and "::: aflc_gym.envs" in api and "::: aflc_gym.curves" in api
    assert set(aflc_gym.__all__) <= listed | set(aflc_gym.envs.__all__) | {"curves"}
    for module in (aflc_gym, aflc_gym.fit, aflc_gym.envs):
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                assert obj.__doc__ and obj.__doc__.strip(), f"{module.__name__}.{name} has no docstring"


def test_result_tables_are_what_the_result_files_give():
    """Every results block of the README and the docs pages is its result
    files' tables as docs/generate.py writes them (so no table is typed by
    hand), and each names the command that made it."""
    run = subprocess.run(
        [sys.executable, str(ROOT / "docs" / "generate.py"), "--check"], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stdout + run.stderr
    blocks = [
        b
        for page in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]
        for b in re.findall(r"<!-- results: .*? -->\n(.*?)<!-- /results -->", page.read_text(), flags=re.S)
    ]
    assert blocks and all(
        "*Made by `" in b and b.index("*Made by `") > 1 for b in blocks
    )  # results, then who made them


def test_a_run_records_its_command_versions_and_machine(tmp_path):
    import json

    import torch

    from aflc_gym import __version__, results

    results.write_run(tmp_path, "aflc-gym benchmark", ["--out", "x y"], {"t": "| a |\n|---|\n| 1 |\n"})
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["command"] == "aflc-gym benchmark --out 'x y'" and meta["tables"] == ["t"]
    assert meta["aflc_gym"] == __version__ and meta["torch"] == torch.__version__
    assert "cores" in meta["machine"] and meta["date"].endswith("UTC")
    assert (tmp_path / "tables" / "t.md").read_text() == "| a |\n|---|\n| 1 |\n"


def test_a_run_kept_in_the_repository_does_not_count_its_own_files_as_changes(tmp_path, monkeypatch):
    from aflc_gym import results

    out = tmp_path / "docs" / "results" / "eval"
    git = {"rev-parse": str(tmp_path), "diff": "docs/results/eval/eval.csv\ndocs/results/eval/tables/force.md"}
    monkeypatch.setattr(results, "_git", lambda *args: git[args[0]])
    assert not results._changed_outside(out)
    git["diff"] += "\naflc_gym/models.py"
    assert results._changed_outside(out)
    git["diff"] = ""
    assert not results._changed_outside(out)
