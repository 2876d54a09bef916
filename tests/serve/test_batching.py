"""Batched serving: a padded batch of sessions computes what each session computes alone, and
concurrent steps through ``PolicyService`` give the actions of the same steps one at a time."""

import threading

import numpy as np
import pytest
import torch

from finevln.backbones import BACKBONES, build_policy
from finevln.backbones.lm_adapter import LMAdapter
from finevln.core.batch import DataDims
from finevln.serve.batching import StepBatcher, PendingStep, split_decision, stack_inference_batches
from finevln.train.sources.base import random_nav_batch

from backbone_helpers import tiny_backbone, tiny_fine

# the embedded backbones: not built from a model directory (the Qwen2.5-VL and NaVILA backbones are)
EMBEDDED = sorted(n for n in BACKBONES if not issubclass(BACKBONES[n], LMAdapter))
DIMS = DataDims(feature_dim=16, grid_hw=(4, 4), text_dim=16, semantic_dim=16, geometric_dim=4, num_slots=3,
                history_frames=2, chunk=4, has_fine_targets=True)


def rows_of_different_lengths(lengths, vocab):
    rows = []
    for i, li in enumerate(lengths):
        b = random_nav_batch(DIMS, 1, instruction_tokens=li, vocab=vocab, with_fine=False, seed=i)
        b.history_mask[0, 0] = i % 2 == 0  # some rows with a padded history frame as well
        rows.append(b)
    return rows


@pytest.mark.parametrize("name", EMBEDDED)
@pytest.mark.parametrize("lm,text", [("llama", "learned"), ("qwen2", "learned"), ("llama", "minilm_contextual")])
def test_padded_batch_equals_each_row_alone(name, lm, text):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    vocab = 30522 if text.startswith("minilm") else 2048
    cfg = tiny_backbone(name, lm, text_embedding=text, vocab_size=vocab)
    policy = build_policy(cfg, tiny_fine(), feature_dim=DIMS.feature_dim, grid_hw=DIMS.grid_hw, text_dim=DIMS.text_dim,
                          semantic_dim=DIMS.semantic_dim, geometric_dim=DIMS.geometric_dim).eval()
    for p in policy.parameters():  # FINE's zero-initialised readout would hide its tokens
        if p.dim() > 1 and not p.abs().any():
            torch.nn.init.normal_(p, std=0.1)
    assert policy.backbone.batchable_act
    if text == "minilm_contextual":  # the process-wide encoder's cache: leave it as other tests expect
        cache = policy.backbone.vlm._instruction_encoder[0]._cache
        before = dict(cache)
        try:
            check_rows(policy, name, vocab)
        finally:
            cache.clear()
            cache.update(before)
    else:
        check_rows(policy, name, vocab)


def check_rows(policy, name, vocab):
    rows = rows_of_different_lengths([5, 12, 8], vocab)
    stacked = stack_inference_batches(rows)
    assert stacked.instruction_ids.shape == (3, 12)
    assert stacked.instruction_mask.sum(1).tolist() == [5, 12, 8]
    with torch.no_grad():
        h_all, f_all = policy.encode(stacked)
        cond_all = policy.backbone.condition(h_all, f_all) if name == "continuous" else \
            policy.backbone.logits(h_all, f_all)
        acts = split_decision(policy.act(stacked), 3)
        for i, row in enumerate(rows):
            h, f = policy.encode(row)
            cond = policy.backbone.condition(h, f) if name == "continuous" else policy.backbone.logits(h, f)
            assert torch.allclose(h, h_all[i: i + 1], atol=1e-5)
            assert torch.allclose(f, f_all[i: i + 1], atol=1e-5)
            assert torch.allclose(cond, cond_all[i: i + 1], atol=1e-5)
            alone = policy.act(row)
            if name == "continuous":  # the same seeded x0 per row: the same waypoints alone or batched
                assert torch.allclose(alone[0], acts[i][0], atol=1e-4) and torch.allclose(alone[1], acts[i][1], atol=1e-5)
            assert policy.backbone.to_command(alone) == pytest.approx(policy.backbone.to_command(acts[i]), abs=1e-4)


def test_batcher_closes_the_window_when_every_session_waits_and_keeps_errors_apart():
    seen = []

    def run(steps):
        seen.append(len(steps))
        for s in steps:
            if s.rgb is None:
                s.error = ValueError("this session's frame")
            else:
                s.command = int(s.rgb.sum())

    batcher = StepBatcher(30.0, threading.Lock(), lambda: 3, run=run)  # a window no test could wait out
    frames = [np.full((2, 2, 3), i, np.uint8) for i in range(2)] + [None]
    out = [None] * 3

    def go(i):
        out[i] = batcher.submit(PendingStep(None, frames[i], None))

    threads = [threading.Thread(target=go, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert seen == [3] and batcher.largest_batch == 3
    assert [o.command for o in out[:2]] == [0, 12] and isinstance(out[2].error, ValueError)
    alone = StepBatcher(30.0, threading.Lock(), lambda: 1, run=run).submit(PendingStep(None, frames[1], None))
    assert alone.command == 12  # one live session: no waiting for others


def test_robots_that_took_turns_at_the_model_merge_into_one_batch():
    """Four robots, each sending its next step as soon as its answer comes: the first steps split
    (two lead while the rest are still on their way), and then the group waiting for the model
    gathers the other group's next steps after it has the lock, so the batches hold all four
    instead of two groups taking turns for good."""
    import time

    sizes = []

    def run(steps):  # a forward that takes a while
        sizes.append(len(steps))
        time.sleep(0.04)
        for s in steps:
            s.command = 0

    batcher = StepBatcher(0.01, threading.Lock(), lambda: 4, run=run)  # a window well below the forward

    def robot(i):
        time.sleep(0.025 * (i % 2))  # two robots start while the first two compute: two groups
        for _ in range(8):
            batcher.submit(PendingStep(None, np.zeros((2, 2, 3), np.uint8), None))
            time.sleep(0.002)  # the answer goes back, the next frame is sent and decoded

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sum(sizes) == 32 and sizes[0] < 4
    assert sizes[1:-1] == [4] * 7, sizes  # the early two robots' last step runs alone at the end


def steps_of(service, instructions, frames, concurrent):
    """Each session's commands over ``frames`` (one list per session)."""
    sids = [service.create({"instruction": text})["session_id"] for text in instructions]
    out = {sid: [] for sid in sids}
    for frame in frames:
        def step(sid):
            out[sid].append(service.step(sid, {"rgb": frame}))

        if concurrent:
            threads = [threading.Thread(target=step, args=(sid,)) for sid in sids]
            for t in threads:
                t.start()
            for t in threads:
                t.join(60)
        else:
            for sid in sids:
                step(sid)
    return [[(r["action"], r["waypoint"], r["stop"]) for r in out[sid]] for sid in sids]


def test_concurrent_sessions_act_as_one_at_a_time(tiny_export):
    import base64
    import io

    from PIL import Image

    from finevln.serve.service import PolicyService

    rng = np.random.default_rng(0)
    frames = []
    for _ in range(3):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(buf, format="PNG")
        frames.append(base64.b64encode(buf.getvalue()).decode())
    instructions = ["walk to the kitchen and stop", "go past the red sofa, then turn left at the lamp",
                    "stop", "enter the bedroom"]
    one_at_a_time = PolicyService(tiny_export[2], batch_window_ms=0)
    assert one_at_a_time.batcher is None
    batched = PolicyService(tiny_export[2], batch_window_ms=2000)  # closes early: all 4 sessions wait
    expected = steps_of(one_at_a_time, instructions, frames, concurrent=False)
    got = steps_of(batched, instructions, frames, concurrent=True)
    assert got == expected
    assert batched.batcher.largest_batch == 4 and batched.batcher.batches_run == len(frames)
