"""Evaluation: the fixed suites, Table I's metrics, the runner behind ``dlotk eval`` and ``dlotk demo``.

* :mod:`dlotk.eval.suites`: the shipped suites (``datasets/eval_straight``,
  ``datasets/eval_diverse``), their generation, and users' own target files as suites.
* :mod:`dlotk.eval.metrics`: per-case results and the paper's Table I columns.
* :mod:`dlotk.eval.runner`: controllers over a suite, every episode logged to MCAP.
* :mod:`dlotk.eval.report`: the comparison table (Markdown, CSV), error-curve PNGs, replay.
"""
