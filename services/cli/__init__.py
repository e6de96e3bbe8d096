"""The ``tgvo`` command line.

Each command group lives in its own module under ``services/cli/`` and exposes ``register(app, bench)``,
adding its commands to the main app and its benchmarks to ``tgvo bench``. Heavy imports (torch, cv2)
happen inside the command functions, so ``tgvo --help`` stays fast.
"""

from __future__ import annotations

import importlib

import typer

COMMAND_MODULES = [
    "services.cli.service_cmd",  # serve, token, demo; bench service
    "services.cli.client_cmd",  # submit, status, list, fetch, cancel, delete
    "services.cli.run_cmd",  # run
    "services.cli.eval_cmd",  # eval
    "services.cli.synth_cmd",  # synth; bench synth
    "services.cli.accuracy_cmd",  # bench accuracy
    "services.cli.mcap_cmd",  # inspect; bench ingest
    "services.cli.classical_cmd",  # bench classical
    "services.cli.train_cmd",  # train; bench model
    "services.cli.distil_cmd",  # distil
    "services.cli.finetune_cmd",  # finetune; bench finetune
]


def build_app() -> typer.Typer:
    """The typer app with every command module registered."""
    app = typer.Typer(help="tgvo: stereo visual odometry as a service.", no_args_is_help=True,
                      add_completion=False, pretty_exceptions_enable=False)
    bench = typer.Typer(help="Benchmarks: accuracy, speed and service figures as JSON.", no_args_is_help=True)
    app.add_typer(bench, name="bench")
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(app, bench)
    return app


def main() -> None:
    """Console-script entry point."""
    build_app()()
