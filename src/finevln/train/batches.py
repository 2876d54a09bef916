"""This rank's batches: one seeded permutation per epoch, split over the ranks, from any step on
(a pure function of seed, epoch and step, so a resumed run reads the batches the uninterrupted one
would)."""

from __future__ import annotations

from typing import Iterator

from torch.utils.data import DistributedSampler

from finevln.core.batch import NavBatch
from finevln.core.config import ConfigError
from finevln.train.sources.base import NavDataset, collate_samples
from finevln.train.distributed import DistInfo


class BatchStream:
    """This rank's local batches, from global step ``start_step`` on, forever (epoch after epoch).

    Global batch k of epoch e is ``perm_e[k*G:(k+1)*G]``; rank r takes every N-th index of
    it (DistributedSampler's split), so the union over ranks is the one-process batch."""

    def __init__(self, dataset: NavDataset, global_batch: int, info: DistInfo, seed: int, start_step: int = 0):
        if global_batch % info.world_size:
            raise ConfigError(f"train.batch_size={global_batch} is not divisible by the {info.world_size} ranks")
        self.dataset = dataset
        self.local = global_batch // info.world_size
        self.sampler = DistributedSampler(dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                          seed=seed, drop_last=True)
        self.batches_per_epoch = len(self.sampler) // self.local
        if self.batches_per_epoch < 1:
            raise ConfigError(f"train.batch_size={global_batch} is larger than the {len(dataset)} training samples")
        self.epoch, self.skip = divmod(start_step, self.batches_per_epoch)

    def __iter__(self) -> Iterator[NavBatch]:
        while True:
            self.sampler.set_epoch(self.epoch)
            indices = list(self.sampler)
            for k in range(self.skip, self.batches_per_epoch):
                chunk = indices[k * self.local : (k + 1) * self.local]
                yield collate_of(self.dataset)([self.dataset[i] for i in chunk])
            self.epoch, self.skip = self.epoch + 1, 0


def collate_of(dataset: NavDataset):
    """A data source may bring its own collate (the prepared store's); else ``collate_samples``."""
    return getattr(dataset, "collate", collate_samples)
