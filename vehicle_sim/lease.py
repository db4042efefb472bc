"""The vehicle's lease: which controller may drive it now, and the fence against every other.

The vehicle is the only place that sees every controller's plans for it, so the fence is
here. Rules:

- The holder is the member the rendezvous rule names over the live, proven members the host
  sees (bus.membership, protocol.member.assign); with none, the default id "" (a lone
  controller, the key every vehicle knew before leases). Each change of holder is a new
  *epoch* (1, 2, ...).
- A plan is accepted only if it is signed with the holder's downlink key
  (``derive_key(fleet, vehicle, "downlink", holder)``) and answers a request this vehicle sent
  in the current epoch, or one of an earlier epoch sent after the last plan it accepted (a
  request nobody has answered: the new holder answers the request it heard last as soon as
  it takes over, which saves the vehicle's own ask a round trip). A plan signed by another
  member is refused ``not_holder``; one that answers any other request of an earlier epoch
  ``old_epoch``. Refused frames move nothing (Codec).
- Hand-over: no sample holds accepted plans from two controllers. A plan from the new holder
  that would be accepted in the same sample as one from the previous holder is refused
  (``handover``); the vehicle asks again in the next sample.
- On a change the vehicle asks the new holder at once if it wants a plan (a request
  outstanding, or failsafe); the plan in its buffer (the previous holder's, accepted while it
  held the lease) stays in force meanwhile: that is the reserve that covers a failover.
- ``double_control`` counts the samples in which plans from two controllers were accepted,
  from the log of accepted plans (sample, signer): the invariant, counted, must be 0.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from stmpc.protocol import Codec
from stmpc.protocol.wire import IFLAG_SIGNED, signature

__all__ = ["Lease"]


class Lease:
    def __init__(self, downlink: Callable[[str], bytes | None], make_codec: Callable[[bytes], Codec],
                 default_codec: Codec) -> None:
        self._downlink = downlink
        self._make_codec = make_codec
        self._codecs: dict[str, Codec] = {"": default_codec}
        self._keys: dict[str, bytes | None] = {}
        self.holder = ""
        self.epoch = 0
        self.members: frozenset[str] = frozenset()
        self.changes = 0
        self._epoch_of: dict[int, tuple[int, int]] = {}  # request_id -> (epoch, order) sent
        self._order = 0  # requests sent so far
        self._order_accepted = 0  # ... when the last plan was accepted
        self._last: tuple[int, str] | None = None  # (sample, signer) of the last accepted plan
        self.accepted_by: dict[str, int] = {}
        self.log: list[tuple[int, str]] = []  # (sample, signer) of every accepted plan
        # per change: [unix time, new holder, unix time of its first plan accepted, unix time
        # since when the vehicle had been asking for a plan then (None: it was not)]
        self.history: list[list[Any]] = []

    def codec(self, cid: str) -> Codec:
        c = self._codecs.get(cid)
        if c is None:
            key = self._key(cid)
            assert key is not None  # (a signer: its key verified the frame)
            c = self._codecs[cid] = self._make_codec(key)
        return c

    def _key(self, cid: str) -> bytes | None:
        """``cid``'s downlink key for this vehicle (None: its key file names no such member)."""
        if cid not in self._keys:
            self._keys[cid] = self._downlink(cid)
        return self._keys[cid]

    def set(self, holder: str, members: frozenset[str]) -> bool:
        """The host's view changed; True if the holder did (a new epoch)."""
        self.members = members
        if holder == self.holder:
            return False
        self.holder = holder
        self.epoch += 1
        self.changes += 1
        self.history.append([round(time.time(), 3), holder, None, None])
        return True

    def sent(self, request_id: int) -> None:
        if len(self._epoch_of) > 2048:
            for rid in list(self._epoch_of)[:512]:
                del self._epoch_of[rid]
        self._order += 1
        self._epoch_of[request_id] = (self.epoch, self._order)

    def signer(self, frame: bytes) -> str | None:
        """The controller whose downlink key signed ``frame``: the holder if it verifies with
        the holder's key, else a live member whose key does, else None."""
        if len(frame) < 13 or not frame[2] & IFLAG_SIGNED:
            return None
        tag, part = frame[-6:], frame[:-6]
        for cid in [self.holder, *sorted((self.members | {""}) - {self.holder})]:
            key = self._key(cid)
            if key is not None and signature(key, part) == tag:
                return cid
        return None

    def refusal(self, request_id: int, sample: int, signer: str) -> str | None:
        """Why a verified plan from ``signer`` is not accepted now (None: it is)."""
        if signer != self.holder:
            return "not_holder"
        epoch, order = self._epoch_of.get(request_id, (None, 0))
        if epoch != self.epoch and (epoch is None or order <= self._order_accepted):
            return "old_epoch"  # (an earlier epoch's request still unanswered is taken)
        if self._last is not None and self._last[0] == sample and self._last[1] != signer:
            return "handover"
        return None

    def accepted(self, sample: int, signer: str, wanted_since: float | None = None) -> None:
        if self.history and self.history[-1][2] is None:
            self.history[-1][2] = round(time.time(), 3)
            self.history[-1][3] = None if wanted_since is None else round(wanted_since, 3)
        self._last = (sample, signer)
        self._order_accepted = self._order
        self.log.append((sample, signer))
        self.accepted_by[signer] = self.accepted_by.get(signer, 0) + 1

    def double_control(self) -> int:
        by_sample: dict[int, set[str]] = {}
        for k, cid in self.log:
            by_sample.setdefault(k, set()).add(cid)
        return sum(1 for s in by_sample.values() if len(s) > 1)

    def refused(self) -> dict[str, int]:
        """Refusals of the member codecs other than the default one (the runner's own)."""
        out: dict[str, int] = {}
        for cid, c in self._codecs.items():
            if cid:
                for k, n in c.refused.items():
                    out[k] = out.get(k, 0) + n
        return out

    def figures(self) -> dict[str, Any]:
        return {"holder": self.holder, "epoch": self.epoch, "changes": self.changes,
                "accepted_by": dict(self.accepted_by), "history": self.history,
                "double_control": self.double_control()}
