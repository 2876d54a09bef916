# NaVILA with FINE at budget D30 (see base.yaml).
base: text_fine.yaml
name: navila_8b_d30_fine
data:
  budget: D30
