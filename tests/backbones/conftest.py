import pytest
import torch

from finevln.core.batch import DataDims


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture
def dims():
    return DataDims(feature_dim=16, grid_hw=(4, 4), text_dim=16, semantic_dim=16, geometric_dim=4, num_slots=3,
                    history_frames=2, chunk=4, has_fine_targets=True)
