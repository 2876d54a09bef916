# InternVLA-N1 DualVLN on Qwen2.5-VL-7B with FINE (see base.yaml).
base: base.yaml
name: qwen2_5_vl_7b_dualvln_fine
