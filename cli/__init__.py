"""The `atlasvla` command: one dispatcher over every room's subcommands.

Each subcommand is a module with `add_arguments(parser)` and `run(args) -> int`, imported only when its
command runs, so `atlasvla info` does not load gRPC and `atlasvla serve` does not load the simulator.
The training tools need the `[train]` extra; without it their commands say how to install it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import NoReturn

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("atlasvla.model.info", "print the resolved model config and parameter counts"),
    "serve": ("atlasvla.server.serve", "start the gRPC policy service"),
    "export-onnx": (
        "atlasvla.model.onnx_export",
        "export a checkpoint's per-step parts to ONNX (serve --runtime onnx)",
    ),
    "collect": ("atlasvla.training.collect", "collect scripted-expert demonstrations in the simulator"),
    "train": ("atlasvla.training.train", "train a policy on a demonstration dataset"),
    "train-expert": (
        "atlasvla.training.train_expert",
        "fine-tune the action expert on conditions cached from a frozen checkpoint",
    ),
    "finetune": (
        "atlasvla.training.finetune_paper",
        "fine-tune the paper preset from a local OpenVLA-7B folder (FSDP, bf16; under torchrun on GPUs)",
    ),
    "export": (
        "atlasvla.training.export",
        "copy a checkpoint for shipping (float16, no optimizer state) with its sampling options set",
    ),
    "eval": ("atlasvla.training.evaluate", "closed-loop evaluation in the simulator"),
    "compare": ("atlasvla.training.compare", "compare the success of `atlasvla eval` JSON files, with exact tests"),
    "demo": ("atlasvla.training.demo", "serve the bundled checkpoint and run closed-loop episodes"),
}

# third-party modules that only the [train] extra (or the client's [pybullet] extra) installs
_EXTRA_MODULES = {"h5py": "train", "tqdm": "train", "matplotlib": "train", "pybullet": "pybullet"}


def _exit_for_missing_extra(name: str, exc: ModuleNotFoundError) -> NoReturn:
    """Turn a missing optional dependency into one line naming the extra to install (exit code 2)."""
    extra = _EXTRA_MODULES.get((exc.name or "").split(".")[0])
    if extra is None:
        raise exc
    where = "atlasvla-client[pybullet]" if extra == "pybullet" else "atlasvla[train]"
    print(
        f"atlasvla {name}: needs {exc.name!r}, which the server install leaves out; "
        f"install it with: pip install '{where}'",
        file=sys.stderr,
    )
    raise SystemExit(2) from exc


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
    try:
        module = importlib.import_module(COMMANDS[name][0])
        cmd_parser = argparse.ArgumentParser(prog=f"atlasvla {name}", description=COMMANDS[name][1])
        module.add_arguments(cmd_parser)
        args = cmd_parser.parse_args(rest)
        code = int(module.run(args) or 0)
        sys.stdout.flush()  # here, so that a reader who left shows below, not as an error at exit
        return code
    except ModuleNotFoundError as exc:
        _exit_for_missing_extra(name, exc)
    except BrokenPipeError:  # the reader of stdout left (`atlasvla info | head`): stop quietly, as a shell tool does
        from atlasvla_client.cli import reader_left

        return reader_left()
