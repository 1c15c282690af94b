"""`atlasvla` command line: one entry point, each subcommand implemented in its own module.

Subcommand modules are imported only when their command runs (no work at import time, and
`atlasvla info` does not pay for gRPC, `atlasvla serve` does not pay for the simulator).
Each module exposes `add_arguments(parser)` and `run(args) -> int`.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("atlasvla.model.info", "print the resolved model config and parameter counts"),
    "serve": ("atlasvla.server.serve", "start the gRPC policy service"),
    "collect": ("atlasvla.model.collect", "collect scripted-expert demonstrations in the simulator"),
    "train": ("atlasvla.model.train", "train a policy on a demonstration dataset"),
    "train-expert": ("atlasvla.model.train_expert",
                     "fine-tune the action expert on conditions cached from a frozen checkpoint"),
    "eval": ("atlasvla.model.evaluate", "closed-loop evaluation in the simulator"),
    "compare": ("atlasvla.model.compare", "compare the success of `atlasvla eval` JSON files, with exact tests"),
    "demo": ("atlasvla.model.demo", "serve the bundled checkpoint and run closed-loop episodes"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="atlasvla", description="AtlasVLA policy: model, service and tools")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        parser.parse_args(argv)  # prints help / the error for an unknown command
        parser.print_help()
        return 2
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[name][0])
    cmd_parser = argparse.ArgumentParser(prog=f"atlasvla {name}", description=COMMANDS[name][1])
    module.add_arguments(cmd_parser)
    args = cmd_parser.parse_args(rest)
    return int(module.run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
