import math

import numpy as np
import pytest
import torch

from finevln.core.motion import relative_waypoints
from finevln.core.batch import NavBatch
from finevln.prepare.geometry import DepthGeometryTeacher
from finevln.train.sources.store import PreparedDataset, collate, collate_with_frames, derangement
from finevln.prepare.parsing import ParserConfig
from finevln.prepare.pipeline import PrepareConfig, prepare_split
from finevln.prepare.store import SplitStore, read_chunk
from finevln.prepare.targets import TargetConfig
from finevln.prepare.teachers import CachedTargetProvider, OnlineTargetProvider, TargetProvider

from prep_helpers import F, L, ToySource, tiny_tower, toy_components, toy_episodes

CFG = PrepareConfig(targets=TargetConfig(max_slots=3), parser=ParserConfig(name="gt"))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    out = tmp_path_factory.mktemp("loader")
    source = ToySource(toy_episodes(2))
    prepare_split(source, out, "train", CFG, toy_components(), data_root="toy", progress=False)
    return out, source


def test_shapes_and_values(store):
    out, _ = store
    ds = PreparedDataset(out, "train", num_slots=2, history=4, chunk=5)
    m = SplitStore(out, "train").manifest()
    assert len(ds) == m["counts"]["frames"]
    batch = collate([ds[i] for i in (0, 3, 17, 20, len(ds) - 1)])
    assert isinstance(batch, NavBatch) and batch.batch_size == 5
    B, Np, Df = 5, 64, ds.data_dims.feature_dim
    assert batch.history_features.shape == (B, 4, Np, Df) and batch.current_features.shape == (B, Np, Df)
    assert batch.landmark_text.shape == (B, 2, 384) and batch.current_boxes.shape == (B, 2, 4)
    assert batch.action_chunk.shape == (B, 5) and batch.trajectory.shape == (B, 5, 3)
    f = batch.fine
    assert f.future_patch_mask.shape == (B, 2, Np) and f.slot_targets("semantic").shape == (B, 2, Np, Df)
    assert f.slot_targets("geometric").shape == (B, 2, Np, 16) and f.counterfactual.shape == (B, 1, Df)  # K = 1 (k = 2)
    # The loader keeps a pool of the batch's distinct future frames, not dense per-slot targets.
    assert f.future_frame.shape == (B, 2) and f.future_semantic.shape[1:] == (Np, Df)
    distinct = sum(len({int(u) for u in arrays_u if u >= 0}) for arrays_u in
                   (read_chunk(SplitStore(out, "train").chunk_path(ds.entries[int(ds._ep[i])]["episode_id"]))[0]
                    ["future_frame"][int(ds._t[i]), :2] for i in (0, 3, 17, 20, len(ds) - 1)))
    assert f.future_semantic.shape[0] == f.future_geometric.shape[0] == distinct
    assert int(f.future_frame.max()) < distinct and bool(((f.future_frame >= 0) == f.future_patch_mask.any(-1)).all())
    assert f.positive.shape == (B, Df) and f.positive_valid.dtype == torch.bool
    # Left-padded history: step 0 has none, step 3 has 3 real frames at the end.
    assert not batch.history_mask[0].any() and batch.history_mask[1].tolist() == [False, True, True, True]
    # Features are the stored f_enc of the frame; the future targets are those of t+_j.
    arrays, _ = read_chunk(SplitStore(out, "train").chunk_path("ep0"))
    assert torch.equal(batch.current_features[1], torch.from_numpy(arrays["semantic"][3].astype(np.float32)))
    assert torch.equal(batch.history_features[1, -1], torch.from_numpy(arrays["semantic"][2].astype(np.float32)))
    for s in range(2):
        u = arrays["future_frame"][3, s]
        if u >= 0:
            assert torch.equal(f.slot_targets("semantic")[1, s], torch.from_numpy(arrays["semantic"][u].astype(np.float32)))
        else:
            assert not f.future_patch_mask[1, s].any() and not f.slot_targets("semantic")[1, s].any()
    # The last step of an episode: STOP, the chunk is -100 after it, no waypoints.
    last = ds[len(ds) - 1]
    assert last["stop"] == 1.0 and last["action_chunk"].tolist() == [0, -100, -100, -100, -100]
    assert not last["trajectory_mask"].any()
    # The trainer's collate gives the same batch (the dataset satisfies its NavDataset).
    from finevln.train.sources.base import collate_samples
    theirs = collate_samples([ds[i] for i in (0, 3, 17, 20, len(ds) - 1)])
    assert torch.equal(theirs.instruction_ids, batch.instruction_ids) and torch.equal(theirs.fine.positive, f.positive)
    # Instruction ids padded with 0 and masked.
    lengths = batch.instruction_mask.sum(1)
    assert (batch.instruction_ids[batch.instruction_mask.logical_not()] == 0).all() and lengths.min() > 3


def test_slots_truncate_and_episode_index_is_stable(store):
    out, _ = store
    full = PreparedDataset(out, "train", num_slots=3)
    one = PreparedDataset(out, "train", num_slots=1)
    a, b = full[5], one[5]
    assert torch.equal(a["fine.future_patch_mask"][:1], b["fine.future_patch_mask"])
    assert torch.equal(a["landmark_text"][:1], b["landmark_text"]) and torch.equal(a["fine.positive"], b["fine.positive"])
    with pytest.raises(ValueError, match="1..3 slots"):
        PreparedDataset(out, "train", num_slots=4)


def test_budget_subset(store):
    out, _ = store
    full = PreparedDataset(out, "train", num_slots=2)
    sub = PreparedDataset(out, "train", num_slots=2, episode_ids=["many", "ep0"])
    assert sub.episode_ids == ["ep0", "many"]  # store order
    assert len(sub) == sum(e["num_frames"] for e in sub.entries) < len(full)
    assert {int(sub[i]["episode_index"]) for i in range(len(sub))} == {full.global_index["ep0"], full.global_index["many"]}
    assert int(sub.action_counts().sum()) == len(sub)
    with pytest.raises(KeyError, match="not in the store"):
        PreparedDataset(out, "train", num_slots=2, episode_ids=["ep0", "ep99"])


def test_trajectory_matches_the_policy_convention():
    yaws = np.array([math.pi / 2] * 3 + [math.pi / 2 + math.radians(15)] * 2)
    pos = np.array([[0, 0, 0], [0, 0, -0.25], [0, 0, -0.5], [0, 0, -0.5], [0, 0, -0.5]], float)
    traj, mask = relative_waypoints(pos, yaws, 0, 6)
    assert np.allclose(traj[:2], [[0.25, 0, 0], [0.5, 0, 0]], atol=1e-6)
    assert np.isclose(traj[2, 2], math.radians(15)) and mask.tolist() == [True] * 4 + [False] * 2
    got, got_mask = relative_waypoints(pos, yaws, 1, 6)
    for i in range(6):  # each waypoint by hand: the displacement projected on forward and left at t = 1
        j = 1 + 1 + i
        if j >= len(pos):
            assert not got_mask[i] and not got[i].any()
            continue
        d = pos[j, [0, 2]] - pos[1, [0, 2]]
        fwd, left = np.array([math.cos(yaws[1]), -math.sin(yaws[1])]), np.array([-math.sin(yaws[1]), -math.cos(yaws[1])])
        assert got_mask[i] and np.allclose(got[i], [d @ fwd, d @ left, yaws[j] - yaws[1]], atol=1e-6)


def test_shuffled_future_placebo_draws_targets_from_another_episode(store):
    out, _ = store
    real = PreparedDataset(out, "train", num_slots=2)
    placebo = PreparedDataset(out, "train", num_slots=2, shuffled_future=True, seed=3)
    d = derangement(len(real.entries), 3)
    assert (d != np.arange(len(d))).all()
    for i in (0, 7, 30):
        s, p = real[i], placebo[i]
        assert torch.equal(s["current_features"], p["current_features"]) and s["action"] == p["action"]
        assert int(p["fine.episode_index"]) != int(s["episode_index"])
        donor = placebo.global_index[placebo.entries[d[real._ep[i]]]["episode_id"]]
        assert int(p["fine.episode_index"]) == donor
    with pytest.raises(ValueError, match="at least 2 episodes"):
        derangement(1, 0)


def test_online_targets_equal_cached_targets(store):
    out, source = store
    idx = [0, 2, 9, 20, 33, 40]
    cached_ds = PreparedDataset(out, "train", num_slots=3)
    cached = collate([cached_ds[i] for i in idx])
    frames_ds = PreparedDataset(out, "train", num_slots=3, targets="frames", demonstrations=source.demonstration)
    batch, future = collate_with_frames([frames_ds[i] for i in idx])
    assert batch.fine is None and len(future.rgb) <= 4 * len(idx)
    online = OnlineTargetProvider(tiny_tower(), DepthGeometryTeacher())  # same frozen weights (seed 0)
    assert isinstance(online, TargetProvider)
    got = online.targets(batch, future)
    want = CachedTargetProvider().targets(cached)
    assert torch.equal(got.future_patch_mask, want.future_patch_mask)
    assert torch.equal(got.positive_valid, want.positive_valid) and torch.equal(got.future_box, want.future_box)
    # Cached targets are float16 on disk: equal up to that rounding.
    for name in ("semantic", "geometric", "positive"):  # the cached loader's frame pool, read per slot
        g = got.positive if name == "positive" else got.slot_targets(name)
        w = want.positive if name == "positive" else want.slot_targets(name)
        assert torch.allclose(g, w, rtol=2e-3, atol=2e-3), name
    assert got.future_semantic.requires_grad is False
    assert torch.equal(got.counterfactual, want.counterfactual)


def test_trainer_store_dataset_reads_it(store):
    from finevln.train.sources.demos import StoreDataset

    out, _ = store
    ds = StoreDataset(PreparedDataset(out, "train", num_slots=2, history=3, chunk=4))
    batch = ds.collate([ds[i] for i in range(4)])
    assert batch.fine is not None and batch.history_features.shape[1] == 3
    assert ds.dims.num_slots == 2 and int(ds.action_counts().sum()) == len(ds)
    assert ds.landmark_parser == "gt"  # read from the store's manifest


def test_steps_to_go_counts_down_to_each_episodes_last_frame(store):
    out, _ = store
    ds = PreparedDataset(out, "train", num_slots=2)
    lengths = [e["num_frames"] for e in ds.entries]
    expected = [n - 1 - t for n in lengths for t in range(n)]
    assert [ds.steps_to_go(i) for i in range(len(ds))] == expected
    stops = [i for i in range(len(ds)) if float(ds[i]["stop"]) == 1.0]
    assert stops and all(ds.steps_to_go(i) == 0 for i in stops)  # the expert's STOP is the last frame
