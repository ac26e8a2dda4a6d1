"""The ``dlotk`` command: thin typer wrappers that build a config and call the library."""

from __future__ import annotations

import typer

from dlotk.cli import collect, dataset, evaluate, plot, replay, rig, run, train

app = typer.Typer(
    name="dlotk",
    help="Shape control of deformable linear objects: collect, log, replay and inspect episodes; train policies; evaluate controllers (start with `dlotk demo`).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register() -> None:
    app.command("demo", help=evaluate.DEMO_HELP)(evaluate.demo)
    app.command("collect", help=collect.HELP)(collect.collect)
    app.command("replay", help=replay.HELP)(replay.replay)
    app.command("eval", help=evaluate.HELP)(evaluate.eval_command)
    app.command("run", help=run.HELP)(run.run_command)
    app.add_typer(dataset.app, name="dataset")
    app.add_typer(train.app, name="train")
    app.add_typer(plot.app, name="plot")
    app.add_typer(rig.app, name="rig")


_register()


def _terminate(signum: int, frame: object) -> None:
    # The default SIGTERM kills this process without unwinding, so worker pools (eval,
    # collect) were never told and went on writing into the dataset. As an exit, the `with`
    # blocks close: pools terminate their workers and open episodes are aborted.
    raise SystemExit(128 + signum)


def main() -> None:
    """Console-script entry point."""
    import signal

    signal.signal(signal.SIGTERM, _terminate)
    app()


if __name__ == "__main__":
    main()
