"""Evaluation: the VLN-CE metrics (``metrics``), the parallel resumable evaluator
(``evaluator``) and report tables (``report``)."""
