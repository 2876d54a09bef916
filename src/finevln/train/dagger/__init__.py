"""DAgger for the embedded benchmark (``dagger:`` of the experiment config, docs/dagger.md):
``config`` (the section), ``rollout`` (one episode driven by the learner and labelled by the
simulator's expert), ``data`` (a round's rollouts as a data root in the generator's layout) and
``rounds`` (round 0 on the demonstrations, then collect -> prepare -> train per round). To the
trainer a round's data is just more batches: the aggregate of prepared stores."""
