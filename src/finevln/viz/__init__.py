"""Interactive recordings of episodes for rerun's viewer (the optional ``viz`` extra):
``demonstration`` (``finevln show --rerun``: frames, landmark boxes, the map and FINE's targets
of a prepared store) and ``rollout`` (``finevln eval --rerun``: the policy against the expert,
its action probabilities, FINE's attention, the instruction swap); ``rerun`` holds the SDK."""
