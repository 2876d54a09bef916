"""Training: the experiment config, one flat loop (one process or torchrun), checkpoints,
data sources, and ``PolicyAgent`` for inference.

    from finevln.train.config import load_experiment
    from finevln.train.loop import train
    result = train(load_experiment("experiments/base_discrete.yaml", ["fine.method=baseline"]))

Submodules are imported on use (``finevln.train.loop`` pulls in torch and transformers).
"""
