# InternVLA-N1 DualVLN on Qwen2.5-VL-7B without FINE (see base.yaml).
base: base.yaml
name: qwen2_5_vl_7b_dualvln_baseline
fine:
  method: baseline
