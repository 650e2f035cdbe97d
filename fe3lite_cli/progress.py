"""A progress bar for ``rollout.run``: scenarios whose episode is over, out of the set."""

from fe3lite.layout import F, Phase


class RolloutProgress:
    """``on_event`` hook (chain it after a trajectory logger): counts, per batch, the rows whose
    episode is over (one small host copy of the phase column per decision step), and says
    when the batch is flying out. ``wants_flyout_steps`` is False: on its own it does not make
    ``rollout.run`` fly out step by step."""

    wants_flyout_steps = False

    def __init__(self, total: int, desc: str = "evaluate", enabled: bool = True):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="scenario", disable=not enabled, leave=False)
        self.enabled = enabled
        self.done = 0

    def __call__(self, kind, sim, rows):
        if not self.enabled:            # a disabled bar has no postfix; and no host sync per step for it
            return
        if kind == "step":
            ph = sim.flags[:rows, F.phase].cpu()
            over = int(((ph != Phase.CONNECTED) & (ph != Phase.APPROACH)).sum())
            self.bar.n = self.done + over
            self.bar.refresh()
        elif kind == "flyout" and self.bar.postfix != "flying out":
            self.bar.set_postfix_str("flying out", refresh=True)
        elif kind == "end":
            self.done += rows
            self.bar.n = self.done
            self.bar.set_postfix_str("", refresh=True)

    def close(self):
        self.bar.close()


def chain(*hooks):
    """One ``on_event`` hook calling each non-None hook in turn; it asks for fly-out steps when
    any of them does."""
    hooks = [h for h in hooks if h is not None]

    def hook(kind, sim, rows):
        for h in hooks:
            h(kind, sim, rows)

    hook.wants_flyout_steps = any(getattr(h, "wants_flyout_steps", True) for h in hooks)
    return hook
