# NaVILA-style text actions on Qwen2.5-VL-7B with FINE (see base.yaml): "The next action is ...".
base: base.yaml
name: qwen2_5_vl_7b_text_fine
backbone:
  name: qwen2_5_vl_text
  qwen:
    prompt: navila
    max_answer_tokens: 16
    unparsable: forward
