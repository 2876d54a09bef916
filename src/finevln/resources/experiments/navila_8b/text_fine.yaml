# NaVILA with FINE at budget D100 (see base.yaml): "The next action is move forward 75 cm."
base: base.yaml
name: navila_8b_text_fine
