"""The typer commands of ``dlotk`` (installed as the package ``dlotk.cli``)."""
