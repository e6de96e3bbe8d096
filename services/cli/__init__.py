"""The ``tgvo`` command line.

Each command group lives in its own module under ``services/cli/`` and exposes ``register(app, bench)``,
adding its commands to the main app and its benchmarks to ``tgvo bench``. Heavy imports (torch, cv2)
happen inside the command functions, so ``tgvo --help`` stays fast.
"""

from __future__ import annotations

import importlib

import typer

COMMAND_MODULES = [
    "services.cli.eval_cmd",
]


def build_app() -> typer.Typer:
    """The typer app with every command module registered."""
    app = typer.Typer(help="tgvo: stereo visual odometry as a service.", no_args_is_help=True,
                      add_completion=False, pretty_exceptions_enable=False)
    bench = typer.Typer(help="Benchmarks: accuracy, speed and service figures as JSON.", no_args_is_help=True)
    app.add_typer(bench, name="bench")
    for module_name in COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        module.register(app, bench)
    return app


def main() -> None:
    """Console-script entry point."""
    build_app()()
