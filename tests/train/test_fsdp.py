"""train.strategy=fsdp (torch FSDP2, fully_shard): 2 gloo ranks follow one process with the same
global batch, resume from a sharded checkpoint is exact, and the final checkpoint loads in the
eval / export loader like a DDP run's.

The two ranks are forked from the test process after its reference run (so torch and
transformers are imported: a rank starts in milliseconds, not the ~10 s of a fresh interpreter),
with torchrun's environment (RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT); the trainer reads
nothing else.
"""

import csv
import json
import multiprocessing
import os
import shutil
import socket

import pytest
import torch
from safetensors.torch import load_file

from finevln.core.config import ConfigError
from finevln.core.state import load_state
from finevln.train.checkpoint import consolidate_checkpoint, resolve_checkpoint
from finevln.train.config import load_experiment
from finevln.train.loop import train

from train_helpers import TINY

# per-step losses and gradient norms of 2 ranks against one process (float32, gloo): the
# reductions run in another order, nothing else differs
RTOL = 1e-4
COMMON = ["train.steps=6", "train.batch_size=8", "train.ckpt_every=3", "train.log_every=1", "train.device=cpu"]


def tiny(out, *overrides):
    return load_experiment(TINY, [f"output_dir={out}", *COMMON, *overrides])


def rows(run):
    return list(csv.DictReader(open(run / "metrics.csv")))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def restart_at(src, dst, step):
    """A copy of run ``src`` whose latest checkpoint is ``step`` (the later ones removed)."""
    shutil.copytree(src, dst)
    for p in (dst / "checkpoints").glob("step_*"):
        if int(p.name.split("_")[1]) > step:
            shutil.rmtree(p)
    (dst / "checkpoints" / "latest.json").write_text(json.dumps({"step": step, "path": f"step_{step:08d}"}))


def _rank(rank, ports, root):
    """One of two forked ranks: an fsdp run, then (a new process group) its resume from step 3."""
    import torch.distributed as dist

    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2")
    os.environ["MASTER_PORT"] = str(ports[0])
    train(tiny(root / "fsdp", "train.strategy=fsdp"), resume=False)
    os.environ["MASTER_PORT"] = str(ports[1])
    dist.init_process_group("gloo")  # train() takes the initialised group and destroys it at the end
    if rank == 0:
        restart_at(root / "fsdp", root / "resumed", 3)
    dist.barrier()
    train(tiny(root / "resumed", "train.strategy=fsdp"))


@pytest.mark.distributed
@pytest.mark.slow
def test_two_fsdp_ranks_match_one_process_resume_exactly_and_export(tmp_path):
    train(tiny(tmp_path / "one"), resume=False)  # the reference: one process (DDP path); warms the imports
    ports = (free_port(), free_port())
    ranks = [multiprocessing.get_context("fork").Process(target=_rank, args=(r, ports, tmp_path)) for r in range(2)]
    for p in ranks:
        p.start()
    try:
        for p in ranks:
            p.join(120)
    finally:
        for p in ranks:
            if p.is_alive():
                p.terminate()
    assert [p.exitcode for p in ranks] == [0, 0], "a rank failed (its traceback is in the captured stderr)"

    one, two, resumed = rows(tmp_path / "one"), rows(tmp_path / "fsdp"), rows(tmp_path / "resumed")
    assert len(one) == len(two) == len(resumed) == 6
    for key in ("loss", "grad_norm"):  # grad_norm: the clipped global norm over both ranks' shards
        a, b = [float(r[key]) for r in one], [float(r[key]) for r in two]
        assert b == pytest.approx(a, rel=RTOL), key
    assert float(one[0]["loss"]) != float(one[-1]["loss"])  # it trained
    for a, b in zip(two, resumed):  # resume from the sharded step-3 checkpoint: the same steps 4-6
        assert {k: v for k, v in a.items() if k != "samples_per_s"} == {k: v for k, v in b.items() if k != "samples_per_s"}

    # layout: shards of model + optimizer at every checkpoint, the full weights at the last
    ckpts = tmp_path / "fsdp" / "checkpoints"
    step3, step6 = ckpts / "step_00000003", ckpts / "step_00000006"
    assert (step3 / "sharded" / ".metadata").is_file() and not (step3 / "model.safetensors").exists()
    assert (step6 / "sharded" / ".metadata").is_file() and (step6 / "model.safetensors").is_file()
    assert (step6 / "state_rank1.safetensors").is_file() and "optimizer" not in load_state(step6 / "state_rank0.safetensors")
    meta = json.loads((step6 / "meta.json").read_text())
    assert meta["sharded"] and meta["strategy"] == "fsdp" and meta["world_size"] == 2

    # the eval / export loader reads the final checkpoint of the run as it reads a DDP run's
    from finevln.eval.agent import check_checkpoint, load_checkpoint_policy

    assert resolve_checkpoint(tmp_path / "fsdp") == step6
    check_checkpoint(tmp_path / "fsdp")
    _, _, _, _, policy = load_checkpoint_policy(tmp_path / "fsdp")
    reference = load_file(str(tmp_path / "one" / "checkpoints" / "step_00000006" / "model.safetensors"))
    state = policy.state_dict()
    assert state.keys() == reference.keys()
    for k in reference:
        assert torch.allclose(state[k], reference[k], atol=1e-5, rtol=0), (k, (state[k] - reference[k]).abs().max())
    # an earlier, sharded-only checkpoint: refused by eval with the way out, then consolidated offline
    with pytest.raises(FileNotFoundError, match="consolidate_checkpoint"):
        resolve_checkpoint(step3)
    consolidate_checkpoint(step3)
    early = load_file(str(step3 / "model.safetensors"))
    reference3 = load_file(str(tmp_path / "one" / "checkpoints" / "step_00000003" / "model.safetensors"))
    assert early.keys() == reference3.keys()
    assert all(torch.allclose(early[k], reference3[k], atol=1e-5, rtol=0) for k in reference3)


def test_one_process_fsdp_with_fine_follows_the_ddp_path(tmp_path):
    """One rank (a one-process group, no torchrun): FINE on, per-group clipping and the gradient
    balance measured every 2 steps through FSDP's own forward/backward; every logged number
    follows the plain path."""
    extra = ["fine.method=fine", "train.grad_norm_every=2", "train.steps=3"]
    train(tiny(tmp_path / "ddp", *extra), resume=False)
    train(tiny(tmp_path / "fsdp", "train.strategy=fsdp", *extra), resume=False)
    a, b = rows(tmp_path / "ddp"), rows(tmp_path / "fsdp")
    keys = ("loss", "L_exp", "L_imp", "grad_norm", "grad_norm_heads", "gn_action", "gn_exp", "gn_imp", "aux_grad_scale")
    assert "gn_action" in a[0] and float(a[0]["gn_imp"]) > 0
    for ra, rb in zip(a, b):
        for k in keys:
            if ra[k]:
                assert float(rb[k]) == pytest.approx(float(ra[k]), rel=RTOL), (ra["step"], k)
    # the strategy is part of the run's identity: an fsdp checkpoint does not resume as DDP
    with pytest.raises(ConfigError, match="train.strategy"):
        train(tiny(tmp_path / "fsdp", *extra))


def test_strategy_is_validated():
    with pytest.raises(ConfigError, match=r"train\.strategy: 'zero3' is not one of \['ddp', 'fsdp'\]"):
        load_experiment(TINY, ["train.strategy=zero3"])


def test_qwen2_5_vl_decoder_layers_are_the_units_and_it_trains(tmp_path):
    """The Qwen2.5-VL backbones: the units are the language model's decoder layers (found by class
    name); a unit mixing trainable dtypes (bf16 weights, fp32 FINE) is refused up front; a
    one-process fsdp run with FINE trains and its final weights load for eval."""
    pytest.importorskip("transformers")
    from finevln.backbones import build_policy
    from finevln.train.fsdp import check_unit_dtypes, decoder_layers

    from contract_cases import DIMS, tiny_qwen, tiny_qwen_dir

    fine = load_experiment(TINY, ["fine.method=fine", "fine.num_slots=3"]).fine
    policy = build_policy(tiny_qwen("qwen2_5_vl_dualvln"), fine, feature_dim=DIMS.feature_dim, grid_hw=DIMS.grid_hw,
                          text_dim=DIMS.text_dim, semantic_dim=DIMS.semantic_dim, geometric_dim=DIMS.geometric_dim)
    layers = decoder_layers(policy)
    assert layers and [id(m) for m in layers] == [id(m) for m in policy.backbone.lm.layers]
    policy.backbone.lm.norm.to(torch.bfloat16)  # what backbone.qwen.dtype=bfloat16 gives the root unit
    with pytest.raises(ConfigError, match=r"mix dtypes \['bfloat16', 'float32'\].*backbone.qwen.dtype=float32"):
        check_unit_dtypes(policy, layers)

    cfg = load_experiment(TINY, [f"output_dir={tmp_path}", "backbone.name=qwen2_5_vl_dualvln",
                                 f"backbone.qwen.model_dir={tiny_qwen_dir()}", "backbone.vlm.max_instruction_tokens=32",
                                 "fine.method=fine", "train.strategy=fsdp", "train.steps=2", "train.ckpt_every=2",
                                 "data.synthetic.num_episodes=4",
                                 "data.synthetic.episode_length=6", "backbone.qwen.gradient_checkpointing=true"])
    result = train(cfg, resume=False)
    log = rows(tmp_path)
    assert len(log) == 2 and float(log[0]["gn_action"]) > 0 and float(log[-1]["L_exp"]) > 0
    from finevln.eval.agent import load_checkpoint_policy

    assert load_checkpoint_policy(result.checkpoint)[0] == result.checkpoint


def test_navila_decoder_layers_are_the_units_and_it_trains(tmp_path):
    """The NaVILA backbone: the units are the Llama decoder layers (the tuned SigLIP layer stays in
    the root); a one-process fsdp run with FINE trains and its final weights load for eval, with
    --model-dir pointing at the checkpoint folder."""
    pytest.importorskip("transformers")
    from finevln.eval.agent import load_checkpoint_policy

    from contract_cases import tiny_navila_dir

    cfg = load_experiment(TINY, [f"output_dir={tmp_path}", "backbone.name=navila",
                                 f"backbone.navila.model_dir={tiny_navila_dir()}", "backbone.navila.tuned_vision_layers=1",
                                 "backbone.vlm.max_instruction_tokens=32", "fine.method=fine", "train.strategy=fsdp",
                                 "train.steps=2", "train.ckpt_every=2", "data.synthetic.num_episodes=4",
                                 "data.synthetic.episode_length=6"])
    result = train(cfg, resume=False)
    log = rows(tmp_path)
    assert len(log) == 2 and float(log[0]["gn_action"]) > 0 and float(log[-1]["L_exp"]) > 0
    ckpt, loaded, _, _, policy = load_checkpoint_policy(result.checkpoint, model_dir=tiny_navila_dir())
    assert ckpt == result.checkpoint and loaded.backbone.navila.model_dir == tiny_navila_dir()
    from finevln.train.fsdp import decoder_layers

    assert [type(m).__name__ for m in decoder_layers(policy)] == ["LlamaDecoderLayer"] * 2
