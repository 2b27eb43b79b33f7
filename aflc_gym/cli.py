"""The ``aflc-gym`` command: one subcommand per job."""

from __future__ import annotations

import sys

_COMMANDS = {
    "benchmark": (
        "aflc_gym.harness.benchmark.cli:benchmark_main",
        "the paper's RMSE, run-time and gamma tables and figures",
    ),
    "generate-data": ("aflc_gym.harness.benchmark.cli:generate_main", "regenerate the synthetic benchmark data set"),
    "accuracy": ("aflc_gym.harness.accuracy", "error of the implicit step against OpenSim 4.6 by step size"),
    "speed": ("aflc_gym.harness.speed", "speed of the batched core against OpenSim 4.6"),
    "env-speed": ("aflc_gym.harness.env_speed", "throughput of the force-tracking environments"),
    "validate": (
        "aflc_gym.harness.validate",
        "the models against real cat-soleus measurements (fits, tables, figures)",
    ),
    "fit-fatigue": (
        "aflc_gym.harness.fatigue",
        "fit the stimulation task's evoked-fatigue preset to Ding et al. 2003's model",
    ),
    "fit-vexat": (
        "aflc_gym.harness.vexat_fit",
        "fit VEXAT to Kirsch et al. 1994 and Herzog & Leonard 2002 through simulation (its fitted preset)",
    ),
    "fit-many": ("aflc_gym.population", "fit a model to many data sets, one Ray task each (needs .[ray])"),
    "warmup": ("aflc_gym.warmup", "compile, once, the compiled env steps a configuration uses (backend='compile')"),
}


def _usage() -> str:
    lines = ["usage: aflc-gym COMMAND [options]   (aflc-gym COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:16s}{help_}" for name, (_, help_) in _COMMANDS.items()]
    lines += ["", "options:", "  -h, --help      this message", "  --version       the installed version"]
    return "\n".join(lines)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] == "--version":
        from . import __version__

        print(f"aflc-gym {__version__}")
        return 0
    if argv[0] not in _COMMANDS:
        print(f"aflc-gym: unknown command {argv[0]!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    import importlib

    target = _COMMANDS[argv[0]][0]
    module, _, func = target.partition(":")
    return getattr(importlib.import_module(module), func or "main")(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
