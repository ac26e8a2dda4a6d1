"""The ``dlotk`` command: thin typer wrappers that build a config and call the library."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="dlotk",
    help="Shape control of deformable linear objects: collect, log, replay and inspect episodes; train policies; evaluate controllers (start with `dlotk demo`).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register() -> None:
    # Imported here so that `dlotk --help` stays fast and one broken optional module
    # cannot take the whole command down at import time.
    from dlotk.cli import collect, dataset, evaluate, plot, replay, train

    app.command("demo", help=evaluate.DEMO_HELP)(evaluate.demo)
    app.command("collect", help=collect.HELP)(collect.collect)
    app.command("replay", help=replay.HELP)(replay.replay)
    app.command("eval", help=evaluate.HELP)(evaluate.eval_command)
    app.add_typer(dataset.app, name="dataset")
    app.add_typer(train.app, name="train")
    app.add_typer(plot.app, name="plot")


_register()


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
