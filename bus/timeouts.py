"""Timeouts from the link: the session open, the whois (admission) query and the lease.

One rule for every node: each timeout is a floor for loopback plus a multiple of the link's
round trip (``--link-rtt-ms``, default 0: loopback; a node that emulates a link passes its
profile's round trip). Each node says the values it uses in one line on stderr.

- session open (Zenoh ``transport/unicast/open_timeout``): the open handshake is two round
  trips (InitSyn/InitAck, OpenSyn/OpenAck); 2 s + 3 round trips. At 2 s each way (4 s round
  trip) that is 14 s; the fixed 2 s it replaces could not open a session past ~500 ms each way.
- whois (admission): one query and its answer, one round trip; 1.5 s + 2 round trips.
- lease (fleet membership, bus.membership): a member is live while its signed announcements
  keep arriving; it is dead ``LEASE_BASE_S`` (1 s: four announcements missed, they go every
  ``HEARTBEAT_S``) after the last one ARRIVED. Timed from arrival, a link's delay does not
  enter it, only the delay's variation: up to 0.75 s (the lease less one heartbeat) is
  jitter, not death; a link whose delay varies more sets ``--lease-timeout``. (It was
  1 s + rtt / 2, which allowed for a variation as large as the whole one-way delay and
  lengthened every silent failover by it.)
- failover (docs/fleet.md, "Failover, the bound"): the new holder answers the request it
  heard last from the vehicle as soon as its own view moves the lease, and the vehicle takes
  the holder's answer to a request of an earlier epoch when no plan has come since
  (vehicle_sim.lease); so the vehicle's own ask on the change is not on the path.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CHECK_S", "HEARTBEAT_S", "LEASE_BASE_S", "SERVE_S", "LinkTimeouts"]

HEARTBEAT_S = 0.25  # a member announces itself this often
LEASE_BASE_S = 1.0  # ... and is dead this long after its last announcement arrived
SERVE_S = 0.3  # a new holder's first answer: its Controller built and a cold solve (measured
# 0.03-0.1 s on these cores), with room
CHECK_S = 0.2  # a fleet controller re-reads its view of the members at least this often,
# whatever the frames it handles (controller.fleet)
OPEN_BASE_MS = 2000
WHOIS_BASE_S = 1.5


@dataclass(frozen=True)
class LinkTimeouts:
    rtt_s: float = 0.0
    lease_s: float | None = None  # configured (else derived)

    @property
    def open_timeout_ms(self) -> int:
        return int(OPEN_BASE_MS + 3 * self.rtt_s * 1000)

    @property
    def whois_s(self) -> float:
        return WHOIS_BASE_S + 2 * self.rtt_s

    @property
    def lease_timeout_s(self) -> float:
        return self.lease_s if self.lease_s else LEASE_BASE_S

    @property
    def failover_bound_s(self) -> float:
        """The longest a vehicle that asks goes unanswered when its holder dies silently (a
        frozen host, a cut with no reset; docs/fleet.md, "Failover"): the new holder's view
        runs the lease out after the dead member's last announcement reached it (one way
        between members), re-reads its view, serves the request it heard last, and the answer
        crosses to the vehicle (one way); a request sent after that crosses both ways. From
        the death or the request, whichever is later: serve + d_v + max(lease + check + d_m,
        d_v), within lease + check + serve + rtt when d_m + d_v and 2 d_v are each at most a
        round trip. A killed member (its token dropped by the router) skips the lease:
        :attr:`failover_killed_s`."""
        return self.lease_timeout_s + self.failover_killed_s

    @property
    def failover_killed_s(self) -> float:
        """... when the router drops the dead member's token: check + serve + one rtt."""
        return CHECK_S + SERVE_S + self.rtt_s

    @property
    def announce_age_s(self) -> float:
        """How old (wall s) an announcement may be when it arrives: 1 s of clock skew plus
        the round trip (a recorded older one is refused)."""
        return 1.0 + self.rtt_s

    def describe(self, who: str) -> str:
        src = "configured" if self.lease_s else "derived"
        return (f"{who}: timeouts from a link round trip of {self.rtt_s * 1000:.0f} ms: session "
                f"open {self.open_timeout_ms} ms, whois {self.whois_s:.2f} s, lease "
                f"{self.lease_timeout_s:.2f} s ({src}), announcements every {HEARTBEAT_S} s, "
                f"failover within {self.failover_bound_s:.2f} s")
