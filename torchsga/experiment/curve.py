"""Per-trial learning curves kept as means over bins of steps, so memory stays flat on long runs."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["BinnedCurve", "ScalarHistory"]


class BinnedCurve:
    """Accumulates a ``[K]`` value per step; stores each trial's mean over every ``bin_size`` steps.

    Memory is ``O(steps / bin_size * K)``: a 1,000,000-step run of 100 trials with 100-step bins
    keeps 10,000 x 100 float64 values (8 MB), on the CPU, in one buffer of ``capacity`` bins (grown
    by doubling if a run goes past it). :meth:`values` returns a view of that buffer, not a copy;
    :meth:`state_dict` a compact copy of the bins completed so far (``torch.save`` of a view writes
    its whole storage: the preallocated bins too). Sums are float64, in step order, so a resumed run
    reproduces the uninterrupted one bit for bit.
    """

    def __init__(self, bin_size: int, n_trials: int, device: torch.device | str | None = None,
                 capacity: int = 64) -> None:
        self.bin_size, self.n_trials = bin_size, n_trials
        self.device = torch.device(device or "cpu")
        self._store = torch.zeros(max(1, capacity), n_trials, dtype=torch.float64)  # completed bins: first _n rows
        self._n = 0
        self._acc = torch.zeros(n_trials, dtype=torch.float64, device=self.device)
        self._count = 0

    def _append(self, means: Tensor) -> None:
        """Append ``means`` ``[m, K]`` (completed bins) to the store, growing it by doubling."""
        m = means.shape[0]
        if self._n + m > self._store.shape[0]:
            grown = torch.zeros(max(2 * self._store.shape[0], self._n + m), self.n_trials, dtype=torch.float64)
            grown[: self._n] = self._store[: self._n]
            self._store = grown
        self._store[self._n : self._n + m] = means
        self._n += m

    def add(self, value: Tensor) -> None:
        self._acc.add_(value)
        self._count += 1
        if self._count == self.bin_size:
            self._append((self._acc / self._count).cpu()[None])
            self._acc.zero_()
            self._count = 0

    def extend_from_sums(self, sums: Tensor, count: int) -> None:
        """Record bins completed elsewhere (the fused fast path): ``sums`` ``[n, K]`` are the
        float64 reward sums of ``n`` full bins; the accumulator, updated in place by the caller,
        now holds ``count`` steps of the next bin."""
        self._append((sums / self.bin_size).cpu())
        self._count = count

    @property
    def accumulator(self) -> Tensor:
        """The float64 ``[K]`` reward sums of the bin in progress, which holds :attr:`pending_count`
        steps. Code that adds rewards itself (the fused fast path) adds to it in place, then
        reports the bins it completed with :meth:`extend_from_sums`."""
        return self._acc

    @property
    def pending_count(self) -> int:
        """How many steps the bin in progress holds (0 to ``bin_size - 1``)."""
        return self._count

    @property
    def steps(self) -> int:
        return self._n * self.bin_size + self._count

    def values(self, include_partial: bool = True) -> tuple[Tensor, Tensor]:
        """``(bin_end_steps [n_bins], per-trial means [n_bins, K])``; the last bin may be partial.
        Without a partial bin, the means are a view of the curve's buffer (do not modify it)."""
        values = self._store[: self._n]
        ends = torch.arange(self.bin_size, (self._n + 1) * self.bin_size, self.bin_size)
        if include_partial and self._count:
            values = torch.cat([values, (self._acc / self._count).cpu()[None]])
            ends = torch.cat([ends, torch.tensor([self.steps])])
        return ends, values

    def window_mean(self, steps: int) -> Tensor:
        """Each trial's mean over the last ``steps`` steps of whole bins (all bins if fewer)."""
        n = max(1, steps // self.bin_size)
        _, values = self.values(include_partial=False)
        if values.shape[0] == 0:
            _, values = self.values()
        return values[-n:].mean(0)

    def state_dict(self) -> dict[str, Any]:
        _, full = self.values(include_partial=False)
        return {"bin_size": self.bin_size, "bins": full.clone(), "acc": self._acc.clone(), "count": self._count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["bin_size"] != self.bin_size or state["acc"].shape != self._acc.shape:
            raise ValueError("curve state does not match this curve's bin size or number of trials")
        bins, count = state["bins"], state["count"]
        if not isinstance(bins, Tensor) or bins.ndim != 2 or bins.shape[1] != self.n_trials:
            got = f"shape {tuple(bins.shape)}" if isinstance(bins, Tensor) else type(bins).__name__
            raise ValueError(f"Invalid curve state: bins has {got}, expected a tensor [bins, {self.n_trials}]")
        if not isinstance(count, int) or isinstance(count, bool) or not 0 <= count < self.bin_size:
            raise ValueError(f"Invalid curve state: count is {count!r}, expected an int in [0, {self.bin_size})")
        bins = bins.to(torch.float64)
        self._store = torch.zeros(max(self._store.shape[0], bins.shape[0]), self.n_trials, dtype=torch.float64)
        self._n = 0
        self._append(bins)
        self._acc.copy_(state["acc"])
        self._count = int(state["count"])


class ScalarHistory:
    """The scalars logged at each interval (``{"step": s, tag: value, ...}``), stored compactly as
    one float64 row per record, not as a list of dicts.

    With ``max_records`` (even, >= 2) the history is bounded: it keeps every ``stride``-th record
    offered, ``stride`` starting at 1, and when ``max_records`` are stored it drops every other
    one and doubles ``stride``. What it keeps is then always the records ``0, stride, 2 stride,
    ...`` of everything offered, in a buffer of ``max_records`` rows (a thinning replaces it by
    another of the same size), so its memory does not grow with the run. Without it, every record
    is kept (the buffer grows by doubling).

    Behaves as a sequence of dicts: ``len(h)``, ``h[i]``, ``for rec in h``. A record may lack tags
    of earlier ones or bring new ones (the episode scalars of a task once its first episode ended;
    the state figures that the fused path logs at some intervals only): ``h[i]`` has the tags its
    record had, and :meth:`column` is NaN where a record lacked the tag.
    """

    def __init__(self, capacity: int = 64, max_records: int | None = None) -> None:
        if max_records is not None and (isinstance(max_records, bool) or not isinstance(max_records, int)
                                        or max_records < 2 or max_records % 2):
            raise ValueError(f"Invalid max_records value: {max_records!r} (expected an even int >= 2, or None)")
        self.tags: list[str] = []
        self.max_records = max_records
        self._capacity = max_records if max_records is not None else max(1, capacity)
        self._store = torch.empty(0, 0, dtype=torch.float64)
        self._has: list[int] = []  # which tags each stored record had: bit i for self.tags[i]
        self._n = 0
        self.stride = 1  # the records kept are every stride-th of those offered
        self._offered = 0

    def append(self, record: dict[str, float]) -> None:
        if not self.tags:
            self.tags = list(record)
            # bounded: the full size at once (and touched), whatever the run's length
            alloc = torch.zeros if self.max_records is not None else torch.empty
            self._store = alloc(self._capacity, len(self.tags), dtype=torch.float64)
        new = [t for t in record if t not in self.tags]
        if new:  # new columns, NaN in the rows before (a new buffer: views handed out stay as they were)
            pad = torch.full((self._store.shape[0], len(new)), float("nan"), dtype=torch.float64)
            self._store = torch.cat([self._store, pad], dim=1)
            self.tags += new
        index = self._offered
        self._offered += 1
        if index % self.stride:
            return
        if self._n == self._store.shape[0]:
            if self.max_records is not None:  # thin: keep records 0, 2 stride, 4 stride, ... (index is one of them)
                half = self._n // 2
                thinned = torch.zeros_like(self._store)  # a new buffer: views handed out stay as they were
                thinned[:half] = self._store[0 : self._n : 2]
                self._store, self._n, self.stride = thinned, half, 2 * self.stride
                self._has = self._has[::2]
            else:
                grown = torch.full((2 * self._n, len(self.tags)), float("nan"), dtype=torch.float64)
                grown[: self._n] = self._store
                self._store = grown
        self._store[self._n] = torch.tensor([float(record.get(t, float("nan"))) for t in self.tags],
                                            dtype=torch.float64)
        self._has.append(sum(1 << i for i, t in enumerate(self.tags) if t in record))
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> dict[str, float]:
        if not -self._n <= i < self._n:
            raise IndexError(i)
        row, has = self._store[i % self._n].tolist(), self._has[i % self._n]
        rec = {tag: value for j, (tag, value) in enumerate(zip(self.tags, row)) if has >> j & 1}
        rec["step"] = int(rec["step"])
        return rec

    def __iter__(self):  # noqa: ANN204
        return (self[i] for i in range(self._n))

    def column(self, tag: str) -> Tensor:
        return self._store[: self._n, self.tags.index(tag)].clone()

    def state_dict(self) -> dict[str, Any]:
        """``values``: a compact copy of the rows stored (``torch.save`` of a view of the buffer
        would write its unused rows too)."""
        return {"tags": list(self.tags), "values": self._store[: self._n].clone(), "stride": self.stride,
                "offered": self._offered, "present": self._present()}

    def _present(self) -> Tensor:
        """``[n, tags]`` bool: which tags each stored record had."""
        rows = [[bool(h >> j & 1) for j in range(len(self.tags))] for h in self._has]
        return torch.tensor(rows, dtype=torch.bool).view(self._n, len(self.tags))

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output. A bounded history given more than ``max_records``
        records (a checkpoint of an unbounded or larger one) keeps every other one, doubling the
        stride, until they fit: what it would have kept had it seen them."""
        values, tags = state["values"], state["tags"]
        if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
            raise ValueError(f"Invalid history state: tags is {tags!r:.100}, expected a list of strings")
        if (not isinstance(values, Tensor) or values.dtype != torch.float64 or values.ndim != 2
                or values.shape[1] != len(tags)):
            got = f"a {values.dtype} tensor of shape {tuple(values.shape)}" if isinstance(values, Tensor) else repr(values)
            raise ValueError(f"Invalid history state: values is {got:.100}, expected a float64 tensor [records, "
                             f"{len(tags)}] (one column per tag)")
        offered, stride = state.get("offered", values.shape[0]), state.get("stride", 1)
        for name, value, low in (("offered", offered, values.shape[0]), ("stride", stride, 1)):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"Invalid history state: {name} is {value!r}, expected an int >= {low}")
        # a history saved before records could lack tags: every tag of every record
        present = state.get("present", torch.ones(values.shape, dtype=torch.bool))
        if not isinstance(present, Tensor) or present.dtype != torch.bool or present.shape != values.shape:
            got = (f"a {present.dtype} tensor of shape {tuple(present.shape)}" if isinstance(present, Tensor)
                   else repr(present))
            raise ValueError(f"Invalid history state: present is {got:.100}, expected a bool tensor of the values' "
                             f"shape {tuple(values.shape)}")
        while self.max_records is not None and values.shape[0] > self.max_records:
            values, present, stride = values[::2], present[::2], 2 * stride
        n = values.shape[0]
        self.tags = list(state["tags"])
        rows = self.max_records if self.max_records is not None else max(64, n)
        self._store = torch.zeros(rows, len(self.tags), dtype=torch.float64)
        self._store[:n] = values
        self._has = [sum(1 << j for j, kept in enumerate(row) if kept) for row in present.to(torch.bool).tolist()]
        self._n = n
        self.stride = stride
        self._offered = offered
