import numpy as np
import pytest
import torch

from finevln.core.config import ConfigError, from_dict
from finevln.prepare.geometry import DEPTH_CHANNELS, DepthGeometryTeacher, GeometryTeacher, GeometryTeacherConfig, VGGTGeometryTeacher, build_geometry_teacher, vggt_input_size, vggt_tokens_to_grid

H = W = 48
K = np.array([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])
C = {name: i for i, name in enumerate(DEPTH_CHANNELS)}


def plane_depth(normal, point, k=K, h=H, w=W):
    """z-depth of the plane {X : n . (X - point) = 0} seen through pinhole k."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u, float)], -1)
    return (n @ np.asarray(point, float)) / (rays @ n), n


def test_tilted_plane_normals_points_and_offsets():
    depth, n = plane_depth([0.3, -0.2, -1.0], [0.0, 0.0, 3.0])
    teacher = DepthGeometryTeacher()
    assert isinstance(teacher, GeometryTeacher) and teacher.dim == 16
    feats = teacher.patch_features(None, depth[None].astype(np.float32), K, (4, 4))
    assert feats.shape == (1, 16, 16) and feats.dtype == np.float32
    normals = feats[0, :, C["normal_x"] : C["normal_z"] + 1]
    # the plane faces the camera (n_z < 0), so every patch normal is n itself
    assert np.allclose(normals, n, atol=1e-3)
    assert np.all(feats[0, :, C["normal_spread"]] < 1e-4)
    points = feats[0, :, : C["point_z"] + 1]
    assert np.allclose((points - [0, 0, 3.0]) @ n, 0, atol=2e-3)  # mean points lie on the plane
    assert np.allclose(feats[0, :, C["plane_offset"]], abs(n @ [0, 0, 3.0]), atol=2e-3)
    assert np.allclose(feats[0, :, C["valid_fraction"]], 1.0)
    assert np.all(feats[0, :, C["edge_fraction"]] == 0)
    d = feats[0, :, C["depth_mean"]]
    assert np.all(feats[0, :, C["depth_min"]] <= d) and np.all(d <= feats[0, :, C["depth_max"]])


def test_fronto_parallel_plane_statistics():
    depth = np.full((2, H, W), 2.0, np.float32)
    feats = DepthGeometryTeacher().patch_features(np.zeros((2, H, W, 3), np.uint8), depth, K, (3, 3))
    f = feats[0]
    assert np.allclose(f[:, C["depth_mean"]], 2) and np.allclose(f[:, C["depth_std"]], 0, atol=1e-6)
    assert np.allclose(f[:, C["normal_x"] : C["normal_z"] + 1], [0, 0, -1], atol=1e-6)
    centre = f[4]  # middle patch of the 3x3 grid looks straight ahead
    assert abs(centre[C["point_x"]]) < 1e-3 and abs(centre[C["point_y"]]) < 1e-3
    assert centre[C["view_cosine"]] == pytest.approx(1.0, abs=1e-4)
    assert f[0, C["point_x"]] < 0 and f[0, C["point_y"]] < 0  # top-left patch: x left, y up (OpenCV)
    assert f[0, C["range_mean"]] > f[4, C["range_mean"]]
    assert np.array_equal(feats[0], feats[1])


def test_invalid_depth_and_edges():
    depth = np.full((1, H, W), 2.0, np.float32)
    depth[0, :12, :12] = 0.0  # top-left 12x12 patch: no valid depth
    depth[0, 24:, :] = 4.0  # a step at row 24: an edge between patch rows 1 and 2
    depth[0, 0, 40] = np.nan
    feats = DepthGeometryTeacher().patch_features(None, depth, K, (4, 4))[0]
    assert np.all(feats[0] == 0)  # patch (0, 0)
    assert feats[3, C["valid_fraction"]] == pytest.approx(1 - 1 / 144)
    assert np.all(np.isfinite(feats))
    rows = feats[:, C["edge_fraction"]].reshape(4, 4)
    assert np.all(rows[1] > 0) and np.all(rows[2] > 0) and np.all(rows[3] == 0)
    assert np.allclose(feats[12:, C["depth_mean"]], 4.0)


def test_uneven_grid_matches_a_loop_and_per_frame_intrinsics():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 5, size=(2, 20, 30)).astype(np.float32)
    ks = np.stack([K, K * [[2], [2], [1]]])
    feats = DepthGeometryTeacher().patch_features(None, depth, ks, (3, 7))
    assert feats.shape == (2, 21, 16)
    rows, cols = (np.arange(20) * 3) // 20, (np.arange(30) * 7) // 30
    for r in range(3):
        for c in range(7):
            block = depth[0][np.ix_(rows == r, cols == c)]
            assert feats[0, r * 7 + c, C["depth_mean"]] == pytest.approx(block.mean(), rel=1e-5)
            assert feats[0, r * 7 + c, C["depth_max"]] == pytest.approx(block.max(), rel=1e-6)
    same = DepthGeometryTeacher().patch_features(None, depth[:1], K, (3, 7))
    assert np.array_equal(same[0], feats[0])
    assert not np.allclose(feats[1, :, 0], DepthGeometryTeacher().patch_features(None, depth[1:], K, (3, 7))[0, :, 0])


def test_bad_inputs_are_clear():
    t = DepthGeometryTeacher()
    with pytest.raises(ValueError, match="depth must be"):
        t.patch_features(None, np.ones((H, W)), K, (2, 2))
    with pytest.raises(ValueError, match="rgb must be"):
        t.patch_features(np.zeros((1, H, W - 1, 3), np.uint8), np.ones((1, H, W)), K, (2, 2))
    with pytest.raises(ValueError, match="grid_hw"):
        t.patch_features(None, np.ones((1, 4, 4)), K, (8, 8))
    with pytest.raises(ValueError, match="intrinsics"):
        t.patch_features(None, np.ones((2, 4, 4)), np.stack([K] * 3), (2, 2))


def test_table_config_and_vggt_messages(tmp_path):
    assert isinstance(build_geometry_teacher(), DepthGeometryTeacher)
    with pytest.raises(ConfigError, match="known geometry teachers: depth, vggt"):
        from_dict(GeometryTeacherConfig, {"name": "dust3r"}, "geometry")
    with pytest.raises(FileNotFoundError, match="geometry.checkpoint"):
        build_geometry_teacher(GeometryTeacherConfig(name="vggt", checkpoint=str(tmp_path / "none.pt")))
    ckpt = tmp_path / "vggt.pt"
    ckpt.write_bytes(b"\0")
    try:
        import vggt  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="needs the 'vggt' package"):
            VGGTGeometryTeacher(ckpt)


def test_vggt_token_layout_helpers():
    assert vggt_input_size(480, 640) == (392, 518)
    assert vggt_input_size(518, 518) == (518, 518)
    b, s, th, tw, c = 2, 1, 4, 6, 3
    patch = torch.arange(th * tw, dtype=torch.float32).reshape(1, 1, th * tw, 1).expand(b, s, -1, c)
    tokens = torch.cat([torch.full((b, s, 5, c), -100.0), patch], 2)  # 1 camera + 4 register tokens
    grid = vggt_tokens_to_grid(tokens, 5, (th, tw), (2, 3))
    assert grid.shape == (2, 6, 3)
    # top-left 2x2 block of the 4x6 token grid holds indices 0, 1, 6, 7
    assert grid[0, 0, 0].item() == pytest.approx((0 + 1 + 6 + 7) / 4)
    with pytest.raises(ValueError, match="patch tokens"):
        vggt_tokens_to_grid(tokens, 4, (th, tw), (2, 3))
