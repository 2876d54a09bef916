# NaVILA with FINE at budget D70 (see base.yaml).
base: text_fine.yaml
name: navila_8b_d70_fine
data:
  budget: D70
