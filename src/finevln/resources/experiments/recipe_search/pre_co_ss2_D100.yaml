# As pre_co_D100 on counterfactual instruction pairs (docs/benchmark.md, "Counterfactual instructions"):
# data/shared2's training episodes share start and heading in pairs and go to different goals;
# the diagnosis also scores the frames where a pair's expert actions part (only the instruction differs).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: pre_co_ss2, recipe: "as pre_co, the training episodes in counterfactual pairs (shared_start=2)"}
data: {root: data/shared2, budget: D100}
fine: {method: baseline}
diagnose: {pairs: true}
