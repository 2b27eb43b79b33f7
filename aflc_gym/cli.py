"""The ``aflc-gym`` command: one subcommand per job."""
from __future__ import annotations

import sys

_COMMANDS = {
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

    module = importlib.import_module(_COMMANDS[argv[0]][0])
    return module.main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
