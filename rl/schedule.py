"""Scenario schedule: which scenario each row of a batched environment plays next.

Both environments draw scenarios through one ``Schedule``: ``rl.env.Fe3liteEnv`` (TorchRL,
on the simulator's device, no host sync) and the Gymnasium adapters of ``rl.gym_env``.

A schedule hands out *positions* 0, 1, 2, ... of a scenario stream to rows as they reset:

- ``assign="shared"``: the rows being reset take the next positions of one counter, in row
  order (rows 1 and 3 reset after position 7 was handed out get 8 and 9).
- ``assign="strided"``: row i of n owns positions i, i + n, i + 2n, ... (its own stream: the
  k-th scenario row i plays does not depend on when the other rows reset).

A position becomes a scenario index through ``size`` and ``order``: with ``size=N`` it is
``order[position % N]`` (``order`` defaults to 0..N-1), with ``size=None`` (an unbounded
generated stream) it is the position itself. ``limit`` (e.g. N for an epoch) stops handing
out positions: a row reset past it gets no scenario (index -1). ``seed`` names the stream
(the generated scenario set the indices refer to); the schedule stores it and does not use it.
"""

import math

import torch

ASSIGN = ("shared", "strided")


class Schedule:
    """Positions of a scenario stream handed to ``n_rows`` rows; see the module docstring."""

    def __init__(self, n_rows: int, *, assign: str, size: int | None = None, limit: int | None = None,
                 device="cpu"):
        if assign not in ASSIGN:
            raise ValueError(f"assign={assign!r} is invalid: must be one of {ASSIGN}")
        if size is not None and size < 1:
            raise ValueError(f"size={size!r} is invalid: must be None (unbounded stream) or >= 1")
        self.n_rows, self.assign, self.size, self.limit = int(n_rows), assign, size, limit
        self.device = torch.device(device)
        self.seed = None
        self.started = False
        # shared: one counter (0-dim); strided: each row's next position
        shape = () if assign == "shared" else (self.n_rows,)
        self._next = torch.zeros(shape, dtype=torch.int64, device=self.device)
        self._limit = torch.full((), 2 ** 62 if limit is None else int(limit), dtype=torch.int64,
                                 device=self.device)
        self._order = None if size is None else torch.arange(size, device=self.device)
        self.restart()
        self.started = False

    def restart(self, seed: int | None = None, order=None):
        """Start the stream again at position 0 (strided: row i at i), for ``seed``; ``order``
        (a permutation of 0..size-1) maps positions to scenario indices from now on."""
        if order is not None:
            if self.size is None:
                raise ValueError("order needs a schedule of fixed size")
            order = torch.as_tensor(order, dtype=torch.int64, device=self.device)
            if sorted(order.tolist()) != list(range(self.size)):
                raise ValueError(f"order must be a permutation of 0..{self.size - 1}")
            self._order = order
        self.seed = seed
        self.started = True
        if self.assign == "shared":
            self._next.zero_()
        else:
            self._next.copy_(torch.arange(self.n_rows, device=self.device))

    def set_next(self, row: int, position: int):
        """Strided: row ``row`` plays ``position`` next, then continues its stride from there."""
        if self.assign != "strided":
            raise RuntimeError("set_next() needs assign='strided'")
        self._next[row] = int(position)

    def take(self, mask: torch.Tensor):
        """Hand the next position to every row where ``mask`` (bool (n_rows,)) is set.

        Returns (index (n_rows,) int64: the scenario index, -1 where a row got none; has (n_rows,)
        bool: masked rows that got a scenario). Pure tensor code: no host sync.
        """
        if self.assign == "shared":
            rank = torch.cumsum(mask.long(), 0) - 1
            pos = self._next + rank
            self._next += mask.long().sum()
        else:
            pos = self._next.clone()
            self._next += torch.where(mask, self.n_rows, 0)
        has = mask & (pos < self._limit)
        if self.size is not None:
            pos = self._order[torch.remainder(pos, self.size)]
        return torch.where(has, pos, torch.full_like(pos, -1)), has

    def exhausted(self) -> torch.Tensor:
        """Bool tensor: every position below ``limit`` has been handed out (shared counter)."""
        return (self._next >= self._limit).all()

    def cycle_length(self) -> int | None:
        """Distinct scenarios one row visits before its stream repeats (None: never repeats)."""
        if self.size is None:
            return None
        if self.assign == "shared":
            return self.size
        return self.size // math.gcd(self.n_rows, self.size)
