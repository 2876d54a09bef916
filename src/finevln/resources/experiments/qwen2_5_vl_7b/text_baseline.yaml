# NaVILA-style text actions on Qwen2.5-VL-7B without FINE (see base.yaml).
base: text_fine.yaml
name: qwen2_5_vl_7b_text_baseline
fine:
  method: baseline
