"""The ``aflc-gym`` command: one subcommand per job."""
from __future__ import annotations

import sys

_COMMANDS = {
    "benchmark": ("aflc_gym.benchmark.cli:benchmark_main", "the paper's RMSE, run-time and gamma tables and figures"),
    "generate-data": ("aflc_gym.benchmark.cli:generate_main", "regenerate the synthetic benchmark data set"),
    "accuracy": ("aflc_gym.accuracy", "error of the implicit step against OpenSim 4.6 by step size"),
    "speed": ("aflc_gym.speed", "speed of the batched core against OpenSim 4.6"),
    "env-speed": ("aflc_gym.envs.speed", "throughput of the force-tracking environments"),
}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in _COMMANDS:
        print("usage: aflc-gym COMMAND [options]\n\ncommands:")
        for name, (_, help_) in _COMMANDS.items():
            print(f"  {name:16s}{help_}")
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    import importlib

    target = _COMMANDS[argv[0]][0]
    module, _, func = target.partition(":")
    return getattr(importlib.import_module(module), func or "main")(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
