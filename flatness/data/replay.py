"""The replay buffer over a stored dataset, one split at a time: what the trainer samples.

Each split is one contiguous slice of the memory-mapped transitions (train coils first,
then val, then test). :func:`make_replay_buffer` wraps it in a plain TorchRL
``TensorDictReplayBuffer`` whose storage is a :class:`GatherStorage`: a ``TensorStorage``
whose reads by an index tensor are a lean gather, because at a few milliseconds per update
the generic ``TensorDict`` indexing is a visible share of training. With ``in_memory=True``
(or a device other than the CPU) the split is copied once into one ``[n, width]`` block per
dtype, so a batch is one row gather per block; otherwise the buffer is a view of the file
(nothing copied) gathered key by key. Actions can be read mapped to ``[-1, 1]`` by the
dataset's bounds (``scale_actions=True``), inside the storage, which costs less than a
transform.

The sampler is TorchRL's: ``RandomSampler`` by default (uniform, with replacement; the same
indices, from the same generator, as ``torch.randint(0, n, (batch_size,))``), or any other
passed as ``sampler=``: a ``PrioritizedSampler`` (the losses write ``"td_error"``; it needs
TorchRL's compiled extension, its sum trees) or a ``SliceSampler`` of consecutive steps of
one coil (``traj_key="coil_id"``), e.g. for a history MDP; where a coil's log has gaps (a
coil of several pieces), ``traj_key=None, end_key=("next", "done")`` cuts at the pieces.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import SliceSampler
    >>> td = TensorDict({"observation": torch.randn(8, 4), "action": torch.full((8, 1), 150.0),
    ...                  "coil_id": torch.arange(8) // 4, "step": torch.arange(8) % 4}, [8])
    >>> meta = {"split_ranges": {"train": [0, 8], "val": [8, 8], "test": [8, 8]},
    ...         "normalisation": {"action": {"low": [100.0], "high": [200.0]}}}
    >>> rb = make_replay_buffer((td, meta), batch_size=4, seed=0, in_memory=True,
    ...                         scale_actions=True)
    >>> batch = rb.sample()
    >>> batch["action"].flatten()  # 150 is the middle of [100, 200]
    tensor([0., 0., 0., 0.])
    >>> sorted(batch.keys())
    ['action', 'coil_id', 'index', 'observation', 'step']
    >>> slices = make_replay_buffer((td, meta), batch_size=4, seed=0, in_memory=True,
    ...     sampler=SliceSampler(slice_len=2, traj_key="coil_id", cache_values=True))
    >>> batch = slices.sample().reshape(2, 2)  # 2 slices of 2 consecutive steps of one coil
    >>> bool((batch["coil_id"][:, 0] == batch["coil_id"][:, 1]).all())
    True
    >>> bool((batch["step"][:, 1] == batch["step"][:, 0] + 1).all())
    True
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.envs.transforms import ActionScaling

from flatness.data.dataset import SPLITS, load_dataset
from flatness.data.mdp import history_index, piece_offsets, stack_history
from flatness.schema import ConfigError

_INDEX_DTYPES = (torch.int64, torch.int32)


def split_view(td: TensorDictBase, meta: dict[str, Any], split: str) -> TensorDictBase:
    """The transitions of ``split`` (a view of the stored slice)."""
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {SPLITS}, got {split!r}")
    start, stop = meta["split_ranges"][split]
    return td[start:stop]


def policy_history(meta: dict[str, Any]) -> int | None:
    """The frames a policy of this dataset observes stacked (``mdp.history``; None for an
    MDP without memory, whose observation is stored as the policy sees it)."""
    mdp = meta.get("mdp", {})
    return int(mdp["history"]) if mdp.get("name") == "history" else None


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


class GatherStorage(TensorStorage):
    """A ``TensorStorage`` over a ``[n]`` TensorDict whose index-tensor reads are lean.

    It is a ``TensorStorage`` in every other respect (``storage[:]``, ``storage[i]``,
    slices, ``set``, ``len``, ``ndim == 1``, ``_storage`` holding the whole TensorDict), so
    TorchRL's samplers and buffers use it as they use a ``TensorStorage``: what it changes is
    only how a 1-D integer index tensor, which every sampler of a 1-D storage returns
    (``RandomSampler``, ``PrioritizedSampler``, ``SliceSampler``), is read:

    * ``pack=True`` (forced on a device other than the CPU): the data is copied once, to
      ``device``, into one ``[n, width]`` block per dtype (the leaves side by side), and
      ``_storage`` holds views into those blocks (so writes and ``storage[:]`` see the same
      memory, with no second copy). A read is then one row gather per block, one cache line
      per row instead of one per key, faster than indexing the TensorDict (docs/results.md,
      "Costs stated in the code").
    * ``pack=False``: ``data`` is kept as given (e.g. a view of a memory-mapped file,
      nothing copied) and a read gathers key by key, skipping ``TensorDict`` indexing.

    ``action_loc`` and ``action_scale``: every read (of any index) returns
    ``(action - action_loc) / action_scale`` at ``action_key`` instead of the stored action
    (and every write maps back, ``action * action_scale + action_loc``), so that a policy
    in ``[-1, 1]`` trains on the physical data; this is the arithmetic of TorchRL's
    ``ActionScaling`` (bit for bit) at a fraction of a transform's per-call cost.

    Indices are drawn where the buffer's generator lives (the CPU unless it is a device
    generator) and moved to ``device``, so a CPU generator's state (saved and restored by a
    checkpoint) gives the same batches on any device.

    With a ``SliceSampler``, pass ``cache_values=True``: the data does not change, and
    otherwise the sampler reads the trajectory key of the whole storage (``storage[:]``,
    actions scaled) at every sample.

    ``history`` (the history MDP's ``mdp.history``): the stored observations are frames,
    each held once, and a read by an index tensor returns at ``"observation"`` and
    ``("next", "observation")`` the last ``history`` frames side by side, oldest first,
    padded at a piece's first transition (:func:`flatness.data.mdp.history_index`, the
    stacking of TorchRL's ``CatFrames``); other reads (``storage[:]``) return the frames.
    ``clip_actions``: scaled actions are clamped to ``[-1, 1]`` (increments scaled by a
    spread that the largest logged moves exceed).

    Args:
        data: a TensorDict of batch size ``[n]`` (the leaves ``[n, ...]``).
        pack: copy into per-dtype blocks (see above).
        device: where the blocks and the sampled batches are.
        action_loc, action_scale: the affine map of the actions (both or neither).
        action_key: where the action is.
        history: stack this many frames on reading (None: observations as stored).
        clip_actions: clamp the scaled actions to ``[-1, 1]``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import RandomSampler, TensorDictReplayBuffer
        >>> data = TensorDict({"observation": torch.randn(10, 4), "action": torch.ones(10, 2),
        ...                    ("next", "done"): torch.zeros(10, 1, dtype=torch.bool)}, [10])
        >>> storage = GatherStorage(data, pack=True, action_loc=torch.tensor([0.0, 1.0]),
        ...                         action_scale=torch.tensor([2.0, 2.0]))
        >>> rb = TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=3)
        >>> rb.sample()["action"]
        tensor([[0.5000, 0.0000],
                [0.5000, 0.0000],
                [0.5000, 0.0000]])
        >>> storage[2]["action"], data[2]["action"]  # read scaled; stored as given
        (tensor([0.5000, 0.0000]), tensor([1., 1.]))
    """

    def __init__(
        self,
        data: TensorDictBase,
        *,
        pack: bool = False,
        device: str | torch.device = "cpu",
        action_loc: torch.Tensor | None = None,
        action_scale: torch.Tensor | None = None,
        action_key: NestedKey = "action",
        history: int | None = None,
        clip_actions: bool = False,
    ) -> None:
        if data.batch_dims != 1:
            raise ValueError(f"GatherStorage takes a TensorDict of batch [n], got {data.shape}")
        if (action_loc is None) != (action_scale is None):
            raise ValueError("action_loc and action_scale go together")
        device = torch.device(device)
        self._packed = pack or device.type != "cpu"
        self._blocks: list[torch.Tensor] | None = None
        if self._packed:
            data = self._pack(data, device)
        super().__init__(data, device=device)
        self._leaves = None if self._packed else list(data.items(True, True))
        self._action_key = action_key
        self._clip = clip_actions
        self._history = history
        if history is not None:
            self._offsets = piece_offsets(data.get("coil_id"), data.get("step")).to(device)
        self._scaling = None
        if action_loc is not None:
            self._scaling = (
                torch.as_tensor(action_loc).to(device),
                torch.as_tensor(action_scale).to(device),
            )

    @property
    def packed(self) -> bool:
        """Whether the data lies in per-dtype blocks (else it is read key by key)."""
        return self._packed

    def _pack(self, data: TensorDictBase, device: torch.device) -> TensorDictBase:
        """Copies ``data`` into the blocks; returns it as views into them."""
        blocks, self._layout = _pack(data)
        self._blocks = [block.to(device) for block in blocks]
        n, views = data.batch_size[0], {}
        for block, (keys, widths, shapes) in zip(self._blocks, self._layout, strict=True):
            for key, part, shape in zip(
                keys, block.split_with_sizes(widths, 1), shapes, strict=True
            ):
                views[key] = part if shape is None else part.view(n, *shape)
        return TensorDict(views, [n])

    def get(self, index: Any) -> TensorDictBase:
        """The rows at ``index`` (actions scaled when asked): a gather for a 1-D index."""
        if isinstance(index, tuple) and len(index) == 1:  # a 1-D storage's coordinates
            index = index[0]
        if isinstance(index, torch.Tensor) and index.ndim == 1 and index.dtype in _INDEX_DTYPES:
            batch = self._gather(index)
        else:
            batch = super().get(index)
            if self._scaling is not None:
                batch = batch.copy()  # a new TensorDict: the stored leaves stay
        if self._scaling is not None:
            loc, scale = self._scaling
            scaled = (batch.get(self._action_key) - loc) / scale
            batch.set(self._action_key, scaled.clamp(-1, 1) if self._clip else scaled)
        return batch

    def _gather(self, index: torch.Tensor) -> TensorDict:
        out = {}
        if self._blocks is not None:
            for block, (keys, widths, shapes) in zip(self._blocks, self._layout, strict=True):
                parts = block.index_select(0, index).split_with_sizes(widths, 1)
                for key, part, shape in zip(keys, parts, shapes, strict=True):
                    out[key] = part if shape is None else part.view(-1, *shape)
        else:
            for key, leaf in self._leaves:
                out[key] = leaf[index]
        batch = TensorDict(out, index.shape)
        if self._history is not None:
            rows = history_index(self._offsets, self._history, index)
            frames = self._storage.get("observation")
            obs, nxt = stack_history(frames, batch.get(("next", "observation")), rows)
            batch.set("observation", obs)
            batch.set(("next", "observation"), nxt)
        return batch

    def set(self, cursor: Any, data: Any, *, set_cursor: bool = True) -> None:
        """Writes ``data`` at ``cursor``, its actions mapped back to the stored units."""
        if self._scaling is not None and isinstance(data, TensorDictBase):
            action = data.get(self._action_key, None)
            if action is not None:
                loc, scale = self._scaling
                data = data.copy().set(self._action_key, action * scale + loc)
        return super().set(cursor, data, set_cursor=set_cursor)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._repack()

    def loads(self, path: Any) -> None:
        super().loads(path)
        self._repack()

    def _repack(self) -> None:
        """After a load replaced the stored leaves: the blocks or leaves read them again."""
        if self._packed:
            self._storage = self._pack(self._storage, self.device)
        else:
            self._leaves = list(self._storage.items(True, True))

    def _rand_given_ndim(self, batch_size: int) -> torch.Tensor:
        # RandomSampler's draw, torch.randint(0, len(storage), (batch_size,)), but on the
        # generator's device (TensorStorage draws on the storage's, which a CPU generator
        # cannot); the buffer moves the index to the storage's device
        device = self._rng.device if self._rng is not None else None
        return torch.randint(0, len(self), (batch_size,), generator=self._rng, device=device)


def _pack(view: TensorDictBase) -> tuple[list[torch.Tensor], list[tuple[list, list, list]]]:
    """The leaves of ``view`` as one ``[n, width]`` block per dtype, and what each holds.

    The layout has one ``(keys, widths, shapes)`` per block: the leaves in column order,
    their widths, and their row shapes where a column slice is not already that shape.
    """
    n = view.batch_size[0]
    groups: dict[torch.dtype, list] = {}
    for key in view.keys(True, True):
        groups.setdefault(view.get(key).dtype, []).append(key)
    blocks, layout = [], []
    for keys in groups.values():
        leaves = [view.get(key) for key in keys]
        columns = [leaf.reshape(n, -1) for leaf in leaves]
        widths = [column.shape[1] for column in columns]
        shapes = [
            None if tuple(leaf.shape[1:]) == (width,) else tuple(leaf.shape[1:])
            for leaf, width in zip(leaves, widths, strict=True)
        ]
        blocks.append(torch.cat(columns, 1))
        layout.append((keys, widths, shapes))
    return blocks, layout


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
    """The replay buffer of one split: a ``TensorDictReplayBuffer`` over a :class:`GatherStorage`.

    By default it samples uniformly with replacement (TorchRL's ``RandomSampler``): a batch
    is the rows ``torch.randint(0, n, (batch_size,), generator=generator)`` of the split,
    with the sampled indices (into the split) at ``"index"``. Pass ``sampler=`` for another
    TorchRL sampler (``PrioritizedSampler(max_capacity=len(split), ...)``;
    ``SliceSampler(traj_key="coil_id", slice_len=..., cache_values=True)`` for slices of
    consecutive steps of one coil).

    Args:
        dataset: a dataset directory, or ``(td, meta)`` as :func:`load_dataset` returns.
        split: ``"train"``, ``"val"`` or ``"test"``.
        batch_size: transitions per sample.
        seed: seeds the buffer's own generator: the same seed gives the same batches.
        generator: use this generator instead (its state can then be saved and restored,
            e.g. by a checkpoint); ``seed`` is then ignored. Neither: torch's global one.
        in_memory: copy the split into RAM first, packed into one block per dtype (faster
            sampling, RAM for the split) instead of a view of the memory-mapped file.
        device: where sampled batches go; other than the CPU, the split is copied there
            (packed) once, and batches are gathered there.
        scale_actions: sample ``"action"`` mapped to ``[-1, 1]`` by the dataset's action
            bounds (the ``loc``/``scale`` of :func:`action_scaling`), as the losses of
            :mod:`flatness.objectives` take it; the stored actions stay physical. Increments
            (scaled by their logged spread) are clamped to ``[-1, 1]``.

    A history MDP's batches hold the stacked observations (:class:`GatherStorage`,
    ``history``); the storage holds each frame once.
        **kwargs: passed to ``TensorDictReplayBuffer`` (``sampler``, ``transform``,
            ``prefetch``, ``priority_key``, ...).

    Example:
        >>> rb = make_replay_buffer(path, "train", batch_size=256, seed=0,  # doctest: +SKIP
        ...                         in_memory=True, scale_actions=True)
        >>> rb.sample()["action"].shape  # doctest: +SKIP
        torch.Size([256, 4])
    """
    view, meta = _sampling_view(dataset, split, batch_size)
    loc = scale = None
    if scale_actions:
        scaling = action_scaling(meta)
        loc, scale = scaling.loc, scaling.scale
    storage = GatherStorage(
        view,
        pack=in_memory,
        device=device,
        action_loc=loc,
        action_scale=scale,
        history=policy_history(meta),
        clip_actions=meta.get("mdp", {}).get("action_kind") == "increment",
    )
    if generator is None and seed is not None:
        generator = torch.Generator().manual_seed(int(seed))
    kwargs.setdefault("sampler", RandomSampler())
    return TensorDictReplayBuffer(
        storage=storage, batch_size=batch_size, generator=generator, **kwargs
    )
