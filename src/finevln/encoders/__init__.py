"""Frozen encoders shared by preparation, the backbones and the agent: the text encoder of the
landmark phrases and the instruction tokenizer (``text``), and the vision tower f_enc with its
pre-training on random views (``vision``)."""
