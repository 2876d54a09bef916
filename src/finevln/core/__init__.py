"""The bottom layer: types and helpers every stage shares, importing nothing else of finevln.

- ``actions``: ``Action``, ``Observation`` and the VLN-CE step sizes;
- ``episodes``: ``Episode``, ``Demonstration``, ``Entity``;
- ``batch``: the typed training batch ``NavBatch`` with ``FineTargets``, and ``DataDims``;
- ``motion``: relative waypoints, the waypoint controller, path helpers;
- ``regions``: the paper's region quantities used by preparation and training alike
  (the future-box patch set B_{t+,j}, Pool(f | B), the counterfactual frame rule);
- ``config``: frozen-dataclass configs from YAML with dotted overrides;
- ``io``: atomic writes.
"""
