"""The ``ghcli`` command line: thin commands, one module per group (``stages_cmd``: the pipeline's stages;
``evaluate_cmd``; ``identify_cmd``; ``control_cmd``: the service; ``plant_sim_cmd``: the simulated greenhouse
played to it; ``bridge_cmd``: the controller on OPC UA; ``tools_cmd``: configuration, store, benchmark),
sharing ``common``'s option types and error handling and ``output``'s files and tables.  It lives beside the
stages, so the library ``ghcli/`` never imports it.

Every stage command accepts ``--config`` (TOML overrides), ``--cache-dir`` (or the GHCLI_CACHE_DIR environment
variable) and ``--json`` (one JSON object on stdout, nothing else there).  Bad input prints one line
``ghcli: error: ...`` on stderr and exits with 2.
"""

from __future__ import annotations

import signal
from typing import Annotated

import typer

from stages.cli import (
    bridge_cmd,
    control_cmd,
    evaluate_cmd,
    identify_cmd,
    plant_sim_cmd,
    stages_cmd,
    tools_cmd,
    tune_cmd,
)
from stages.cli.common import Group, echo

app = typer.Typer(
    cls=Group,
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    pretty_exceptions_enable=False,
    help="Two-level optimal greenhouse control (economic day plan -> tracking NMPC -> imitating network).",
)
cache_app = typer.Typer(cls=Group, no_args_is_help=True, rich_markup_mode=None,
                        help="Inspect and tidy the artifact store.")
config_app = typer.Typer(cls=Group, no_args_is_help=True, rich_markup_mode=None, help="The effective configuration.")
bridge_app = typer.Typer(cls=Group, no_args_is_help=True, rich_markup_mode=None,
                         help="The controller on a climate computer's bus (docs/control.md).")


def _print_version(value: bool) -> None:
    if value:
        from ghcli import __version__

        echo(f"ghcli {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", is_eager=True, callback=_print_version, help="Print the version and exit.")
    ] = False,
) -> None:
    """Two-level optimal greenhouse control (economic day plan -> tracking NMPC -> imitating network)."""


for name, fn in (("weather", stages_cmd.weather_command), ("plan", stages_cmd.plan), ("nmpc", stages_cmd.nmpc),
                 ("generate", stages_cmd.generate), ("train", stages_cmd.train), ("export", stages_cmd.export),
                 ("tune", tune_cmd.tune), ("evaluate", evaluate_cmd.evaluate), ("identify", identify_cmd.identify),
                 ("control", control_cmd.control), ("plant-sim", plant_sim_cmd.plant_sim), ("bench", tools_cmd.bench)):
    app.command(name)(fn)
app.add_typer(cache_app, name="cache")
app.add_typer(config_app, name="config")
app.add_typer(bridge_app, name="bridge")
bridge_app.command("opcua")(bridge_cmd.bridge_opcua)
config_app.command("show")(tools_cmd.config_show)
for name, fn in (("ls", tools_cmd.cache_ls), ("verify", tools_cmd.cache_verify), ("gc", tools_cmd.cache_gc)):
    cache_app.command(name)(fn)


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    finally:  # the work is done and reported: a Ctrl-C during interpreter shutdown must not turn the exit into a kill
        signal.signal(signal.SIGINT, signal.SIG_IGN)
