# NaVILA without FINE at budget D100 (see base.yaml): the same steps, w_e = w_i = 0.
base: text_fine.yaml
name: navila_8b_text_baseline
fine:
  method: baseline
