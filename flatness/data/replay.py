"""Replay buffers over a stored dataset, one split at a time, for the trainer.

Each split is one contiguous slice of the memory-mapped transitions (train coils first,
then val, then test), so a split's buffer is a view of the file: nothing is copied unless
``in_memory=True`` asks for it (faster sampling, RAM for the split).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.envs.transforms import ActionScaling

from flatness.data.dataset import SPLITS, load_dataset
from flatness.schema import ConfigError


def split_view(td: TensorDictBase, meta: dict[str, Any], split: str) -> TensorDictBase:
    """The transitions of ``split`` (a view of the stored slice)."""
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {SPLITS}, got {split!r}")
    start, stop = meta["split_ranges"][split]
    return td[start:stop]


def action_scaling(meta: dict[str, Any], replay: bool = True) -> ActionScaling:
    """TorchRL's ``ActionScaling`` between the dataset's action bounds and ``[-1, 1]``.

    ``replay=True``: a forward-only transform for a replay buffer, mapping the stored
    physical actions to ``[-1, 1]`` on sampling (the stored data is untouched). ``False``:
    the two-way transform for an environment, so that a policy acting in ``[-1, 1]`` drives
    the mill in physical units.
    """
    action = meta["normalisation"]["action"]
    low = torch.tensor(action["low"], dtype=torch.float32)
    high = torch.tensor(action["high"], dtype=torch.float32)
    loc, scale = (high + low) / 2, (high - low) / 2
    if replay:
        return ActionScaling(in_keys_inv=[], in_keys=["action"], loc=loc, scale=scale)
    return ActionScaling(loc=loc, scale=scale)


def _sampling_view(dataset, split: str, batch_size: int) -> tuple[TensorDictBase, dict]:
    """The split to sample from and the dataset's meta, with the arguments checked."""
    td, meta = load_dataset(dataset) if isinstance(dataset, str | Path) else dataset
    view = split_view(td, meta, split)
    if view.batch_size[0] == 0:
        raise ConfigError(f"split {split!r} of the dataset is empty; change data.split")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    return view, meta


def make_replay_buffer(
    dataset: str | Path | tuple[TensorDictBase, dict[str, Any]],
    split: str = "train",
    batch_size: int = 256,
    seed: int | None = None,
    in_memory: bool = False,
    device: str | torch.device = "cpu",
    scale_actions: bool = False,
    generator: torch.Generator | None = None,
    **kwargs: Any,
) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` sampling uniformly (with replacement) from one split.

    Args:
        dataset: a dataset directory, or ``(td, meta)`` as :func:`load_dataset` returns.
        split: ``"train"``, ``"val"`` or ``"test"``.
        batch_size: transitions per sample.
        seed: seeds the buffer's own generator: the same seed gives the same batches.
        generator: use this generator instead (its state can then be saved and restored,
            e.g. by a checkpoint); ``seed`` is then ignored.
        in_memory: copy the split into RAM first (faster sampling) instead of a view.
        device: where sampled batches go.
        scale_actions: sample ``"action"`` mapped to ``[-1, 1]`` by the dataset's action
            bounds (:func:`action_scaling`), as the losses of :mod:`flatness.objectives` take it.
        **kwargs: passed to ``TensorDictReplayBuffer`` (``transform``, ``prefetch``, ...).

    Example:
        >>> from flatness.data.replay import make_replay_buffer
        >>> rb = make_replay_buffer(path, "train", batch_size=256, seed=0)  # doctest: +SKIP
        >>> rb.sample()["action"].shape  # doctest: +SKIP
        torch.Size([256, 4])
    """
    view, meta = _sampling_view(dataset, split, batch_size)
    if in_memory:
        view = view.clone()
    if generator is None and seed is not None:
        generator = torch.Generator().manual_seed(int(seed))
    rb = TensorDictReplayBuffer(
        storage=TensorStorage(view, device=device),
        sampler=RandomSampler(),
        batch_size=batch_size,
        generator=generator,
        **kwargs,
    )
    if scale_actions:
        rb.append_transform(action_scaling(meta))
    return rb


class IndexSampler:
    """Uniform batches of one split by index: the trainer's fast path to the replay buffer.

    Draws exactly the indices that :func:`make_replay_buffer`'s ``RandomSampler`` draws from
    the same generator (``torch.randint(0, n, (batch_size,))``) and gathers each stored
    tensor once, so it returns the same batches (with ``scale_actions``, the same scaled
    actions) without the buffer's per-call machinery: about 2x faster sampling, which
    matters once an update takes a few milliseconds. No ``"index"`` key is added and no
    transforms run; use :func:`make_replay_buffer` for those.

    Args: as :func:`make_replay_buffer`. On a device other than the CPU, the split is copied
    there once, so batches are gathered on the device.

    Example:
        >>> sampler = IndexSampler(path, "train", 256, seed=0, scale_actions=True)  # doctest: +SKIP
        >>> sampler.sample()["action"].abs().max() <= 1  # doctest: +SKIP
        tensor(True)
    """

    def __init__(
        self,
        dataset: str | Path | tuple[TensorDictBase, dict[str, Any]],
        split: str = "train",
        batch_size: int = 256,
        seed: int | None = None,
        in_memory: bool = False,
        device: str | torch.device = "cpu",
        scale_actions: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        view, meta = _sampling_view(dataset, split, batch_size)
        self.device = torch.device(device)
        if generator is None and seed is not None:
            generator = torch.Generator().manual_seed(int(seed))
        self.generator = generator  # None: torch's global generator, as the buffer
        self.batch_size = batch_size
        self._n = view.batch_size[0]
        self._packed = in_memory or self.device.type != "cpu"
        if self._packed:
            # the split's copy, as one [n, width] block per dtype on the device: a batch is
            # then one row gather per dtype (one cache line per row), not one per key
            blocks, self._layout = _pack(view)
            self._blocks = [block.to(self.device) for block in blocks]
        else:  # a view of the memory-mapped file: gather key by key
            self._leaves = {key: view.get(key) for key in view.keys(True, True)}
        self._scaling = None
        if scale_actions:
            scaling = action_scaling(meta)
            self._scaling = (scaling.loc.to(self.device), scaling.scale.to(self.device))

    def __len__(self) -> int:
        return self._n

    def sample(self) -> TensorDict:
        """One batch ``[batch_size]`` drawn uniformly with replacement."""
        index = torch.randint(0, self._n, (self.batch_size,), generator=self.generator)
        if self.device.type != "cpu":
            index = index.to(self.device, non_blocking=True)
        if self._packed:
            rows = [block[index] for block in self._blocks]
            batch = TensorDict(
                {key: rows[b][:, lo:hi].view(-1, *shape) for key, b, lo, hi, shape in self._layout},
                [self.batch_size],
            )
        else:
            batch = TensorDict({k: v[index] for k, v in self._leaves.items()}, [self.batch_size])
        if self._scaling is not None:
            loc, scale = self._scaling
            batch.set("action", (batch.get("action") - loc) / scale)
        return batch


def _pack(view: TensorDictBase) -> tuple[list[torch.Tensor], list[tuple]]:
    """The leaves of ``view`` as one ``[n, width]`` block per dtype, and where each lies."""
    n = view.batch_size[0]
    groups: dict[torch.dtype, list] = {}
    for key in view.keys(True, True):
        groups.setdefault(view.get(key).dtype, []).append(key)
    blocks, layout = [], []
    for b, keys in enumerate(groups.values()):
        columns, lo = [], 0
        for key in keys:
            leaf = view.get(key)
            columns.append(leaf.reshape(n, -1))
            width = columns[-1].shape[1]
            layout.append((key, b, lo, lo + width, tuple(leaf.shape[1:])))
            lo += width
        blocks.append(torch.cat(columns, 1))
    return blocks, layout
