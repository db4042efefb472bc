"""A trigger policy on a TDMA channel: the inner rule's next trigger snapped to the vehicle's
slot (``model.tdma.snap_interval``): a whole number of cycles, at least one, and no longer
than one slot's frame can carry.

Rule: where the snap shortens the interval to one the inner rule also certified (its
``certified`` list: the rule picks the largest m such that every m' <= m passes), that m''s
promise and candidate are kept and checked; where it lengthens it, or the rule certified
nothing there, the promise (eq. 24) was made for another instant, so none is claimed
(``promise=None``: nothing is checked, nothing pretended).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from stmpc.controller.policies import TriggerContext, TriggerDecision, TriggerPolicy
from stmpc.model.tdma import snap_interval

__all__ = ["GrantPolicy", "SlotPolicy"]


class SlotPolicy:
    def __init__(self, inner: TriggerPolicy, period_s: float, cycle_s: float,
                 lead_samples: int, samples_cap: int) -> None:
        self.inner = inner
        self.name = inner.name
        self.dual_mode = inner.dual_mode
        self.tracks = bool(getattr(inner, "tracks", False))  # a tracking rule stays one
        self.period_s = period_s
        self.cycle_s = cycle_s
        self.lead_samples = lead_samples
        self.samples_cap = samples_cap
        self.snapped = 0  # decisions whose interval the snap changed
        self.kept = 0  # of them, those whose promise a shorter certified interval kept

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        d = self.inner.decide(ctx)
        m = snap_interval(d.interval_samples, self.period_s, self.cycle_s, self.lead_samples,
                          self.samples_cap)
        if m == 0:  # not one cycle fits a slot: the plan cannot be carried; say so by size
            m = round(self.cycle_s / self.period_s)
        send = min(max(d.send_samples, m + self.lead_samples), self.samples_cap)
        if m == d.interval_samples:
            return replace(d, send_samples=send)
        self.snapped += 1
        kept = [c for c in d.certified if c[0] == m]
        if kept:
            self.kept += 1
            return replace(d, interval_samples=m, promise=kept[0][1],
                           switch_sample=kept[0][2], send_samples=send)
        return replace(d, interval_samples=m, promise=None, send_samples=send)


class GrantPolicy:
    """A trigger policy on a demand-assigned channel (``model.dtdma``): no cycle to snap to.
    The interval is at least ``min_samples`` (the shortest lead a grant gives: the next
    request is measured no earlier than this plan's start) and at most ``samples_cap`` less
    the current lead (one broadcast carries the plan and the lead past it); the plan sent
    covers the interval and ``lead_samples`` past it where a broadcast carries that. The
    promise rule is :class:`SlotPolicy`'s: a shorter interval the rule certified keeps its
    promise, a longer one has none."""

    def __init__(self, inner: TriggerPolicy, min_samples: int, lead_samples: int,
                 samples_cap: int, current_lead: Callable[[], int] = lambda: 0) -> None:
        self.inner = inner
        self.name = inner.name
        self.dual_mode = inner.dual_mode
        self.tracks = bool(getattr(inner, "tracks", False))
        self.min_samples = max(1, min_samples)
        self.lead_samples = lead_samples
        self.samples_cap = samples_cap
        # the lead of the request being answered, in samples: the controller sends that many
        # inputs past the interval, so the interval leaves room for them in one broadcast
        self.current_lead = current_lead
        self.snapped = 0
        self.kept = 0

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        d = self.inner.decide(ctx)
        room = max(1, self.samples_cap - self.current_lead())
        m = min(max(d.interval_samples, self.min_samples), room)
        send = min(max(d.send_samples, m + self.lead_samples), self.samples_cap)
        if m == d.interval_samples:
            return replace(d, send_samples=send)
        self.snapped += 1
        # a shorter interval the rule certified keeps its promise; a longer one has none
        kept = [c for c in d.certified if c[0] == m] if m < d.interval_samples else []
        if kept:
            self.kept += 1
            return replace(d, interval_samples=m, promise=kept[0][1],
                           switch_sample=kept[0][2], send_samples=send)
        return replace(d, interval_samples=m, promise=None, send_samples=send)
