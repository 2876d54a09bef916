# As pre_co_D100, the language model initialised with std 0.1 instead of transformers' 0.02
# (docs/grounding.md, "What held exist / where back"): its own pretraining (a new cache key).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: pre_co_i10, recipe: "as pre_co, the LM initialised with std 0.1 (pretraining and all)"}
data: {budget: D100}
fine: {method: baseline}
backbone: {vlm: {init_std: 0.1}}
