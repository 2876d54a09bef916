# NaVILA without FINE at budget D70 (see base.yaml).
base: text_baseline.yaml
name: navila_8b_d70_baseline
data:
  budget: D70
