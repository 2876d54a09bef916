"""Running sets of configs: ``jobs`` trains, evaluates and diagnoses a list of runs (skipping
what is done, resuming what is not, N processes); ``reproduce`` reads an experiment folder
(``experiments/<name>/``) into such a list and writes its summary and report. Used by
``finevln demo``, ``finevln reproduce`` and every committed experiment.

Layer: above ``train`` and ``eval`` (it calls both), below ``serve`` and the CLI.
"""
