"""The README's two opening commands stay true: CI runs the test command verbatim."""
import pathlib
import re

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
