"""n-step returns for the trainer: TorchRL's ``MultiStepTransform`` over the collector's time steps.

The collector hands the trainer one batched time step at a time, shape (B,) (one row per running
scenario). ``NStepReturns.push`` stacks it on the last n steps of each row (TorchRL's
``MultiStepTransform``, used outside a replay buffer so that its output can be filtered before
storage) and returns the transitions whose n-step window is now complete::

    s_t, a_t, R_t = sum_{i<k} gamma^i r_{t+i},  s'_t = s_{t+k},  steps_to_next_obs = k,

where k = n, or fewer when the episode ended (terminated or truncated) inside the window. The
learners bootstrap with gamma^k: ``y = R_t + gamma^k (1 - terminated) max-Q(s_{t+k})``
(TorchRL's TD(0) estimator reads ``steps_to_next_obs``; the fused learner does the same).

One correction to TorchRL's transform: it leaves the done keys (``terminated``, ``truncated``,
``done``) at their first step's values while it moves ``s'`` to the end of the window, so a
window that reaches a terminal state would bootstrap from it. Here the end-of-window flags are
carried along under other keys (which the transform gathers at the window's end like ``s'``) and
put back in place. The ``valid`` flag of the window's first step decides whether it is stored
(idle rows carry no transition).

Transitions come out n steps after they were collected (TorchRL keeps n steps, one more than the
window needs); the steps still held when an epoch ends come out at the start of the next one,
unchanged (every window is closed by its episode's end). The held steps are saved in
``last.pt`` so that a resumed run is the same as one never interrupted.

Cost: ``push`` adds two host reads per collected step to the trainer's one (TorchRL's transform
counts the episodes in the window with ``.item()``; the number of valid rows sizes the rows
picked), and a few TensorDict operations on (B, n + 1) steps.
"""

import torch
from tensordict import TensorDict
from torchrl.envs.transforms import MultiStepTransform

DONE = ("terminated", "truncated", "done")
END = {k: f"{k}_at_window_end" for k in DONE}


class NStepReturns:
    def __init__(self, n_steps: int, gamma: float):
        if not isinstance(n_steps, int) or isinstance(n_steps, bool) or n_steps < 2:
            raise ValueError(f"n_steps={n_steps!r} is invalid: must be an int >= 2 (1 needs no n-step transform)")
        self.n_steps = n_steps
        self.transform = MultiStepTransform(n_steps=n_steps, gamma=gamma)

    def push(self, step: TensorDict, keys):
        """step: one collected time step (B,), with ``keys`` and ("next", "valid"). Returns the
        completed n-step transitions of valid rows (keys + "steps_to_next_obs"), or None."""
        td = step.select(*keys, ("next", "valid")).unsqueeze(-1)          # (B, 1): time is the last dim
        nxt = td.get("next")
        for k in DONE:
            nxt.set(END[k], nxt.get(k).clone())
        td.set("valid_at_start", nxt.get("valid").clone())
        out = self.transform.inv(td)
        if out is None:                       # fewer than n + 1 steps seen so far
            return None
        out = out.reshape(-1)
        nxt = out.get("next")
        for k in DONE:
            nxt.set(k, nxt.get(END[k]))
        valid = out.get("valid_at_start")
        n = int(valid.sum())
        if not n:
            return None
        rows = torch.nonzero_static(valid, size=n).squeeze(1)
        return out.select(*keys, "steps_to_next_obs")[rows]

    def state_dict(self) -> dict:
        buf = self.transform._buffer
        return {"n_steps": self.n_steps, "buffer": None if buf is None else buf.to_dict(),
                "batch_size": None if buf is None else list(buf.batch_size)}

    def load_state_dict(self, sd: dict):
        if sd.get("n_steps") != self.n_steps:
            raise ValueError(f"n-step state holds n_steps={sd.get('n_steps')!r}, this run has {self.n_steps}")
        self.transform._buffer = (None if sd["buffer"] is None
                                  else TensorDict.from_dict(sd["buffer"], batch_size=sd["batch_size"]))
