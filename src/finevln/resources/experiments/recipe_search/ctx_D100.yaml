# No pretraining; frozen MiniLM contextual instruction states instead of frozen token embeddings.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: ctx, recipe: "no pretraining, frozen MiniLM contextual instruction states"}
data: {budget: D100}
fine: {method: baseline}
grounding: {pretrain: false, cotrain_weight: 0.0}
backbone: {vlm: {text_embedding: minilm_contextual}}
