"""``taskgraph``: the model zoo's command line."""

from __future__ import annotations

import typer

app = typer.Typer(
    help="Task-graph models: training, cross-validation, export.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


@app.command()
def version() -> None:
    """Print the toolkit version."""
    from taskgraph_models import __version__

    typer.echo(__version__)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
