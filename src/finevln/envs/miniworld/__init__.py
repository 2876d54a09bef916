"""The embedded benchmark: procedural MiniWorld houses built from JSON scene specs
(``finevln.datasets.scenes``), the env (``env``), the shortest-path expert (``expert``),
routes and instructions, random views for the vision tower (``views``), top-down drawing
(``topdown``) and the generator that writes VLN-CE episodes and LeRobot demonstrations
(``generate``, ``generate_worker``)."""

# The embedded houses' success threshold (docs/benchmark.md, "Success threshold"): rooms are
# 3.6-5.6 m wide, so VLN-CE's 3.0 m would accept stopping almost anywhere in the goal's room or
# the next one.
EMBEDDED_SUCCESS_DISTANCE = 1.5
