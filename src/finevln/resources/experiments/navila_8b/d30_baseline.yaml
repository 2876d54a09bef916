# NaVILA without FINE at budget D30 (see base.yaml).
base: text_baseline.yaml
name: navila_8b_d30_baseline
data:
  budget: D30
