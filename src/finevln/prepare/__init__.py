"""Demonstrations -> future supervision (``finevln prepare``): landmark parsing (``parsing``),
detection (``detection``), future-frame selection and teacher targets (``targets``,
``teachers``, ``geometry``), counterfactual negatives (``counterfactuals``), the prepared store
(``store``) and the pipeline that runs them (``pipeline``)."""
