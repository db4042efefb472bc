"""The link emulator: loss is counted, delay and the bandwidth cap order and space frames."""

from __future__ import annotations

import queue
import time

import pytest

from stmpc.model.link import PRESETS, EmulatedSender, LinkProfile, parse_link


def _collect(profile: LinkProfile, frames: list[bytes], seed: int = 0, scale: float = 1.0):
    got: queue.Queue[tuple[float, bytes]] = queue.Queue()
    s = EmulatedSender(lambda b: got.put((time.monotonic(), b)), profile, seed=seed,
                       time_scale=scale)
    t0 = time.monotonic()
    for f in frames:
        s.send(f)
    out = []
    for _ in range(len(frames) - s.dropped):
        t, b = got.get(timeout=15)  # longer than any delay here, shorter than unscaled
        out.append((t - t0, b))
    s.close()
    return s, out


def test_loss_is_seeded_and_counted() -> None:
    frames = [bytes([i]) for i in range(200)]
    s1, out1 = _collect(LinkProfile(loss=0.3), frames, seed=4)
    s2, out2 = _collect(LinkProfile(loss=0.3), frames, seed=4)
    assert s1.dropped == s2.dropped and [b for _, b in out1] == [b for _, b in out2]
    assert 30 < s1.dropped < 90 and s1.sent == 200
    assert len(out1) + s1.dropped == 200


def test_delay_and_bandwidth_cap() -> None:
    # 10 frames of 50 bytes at 4000 bit/s: 0.1 s each on the link, plus 0.05 s delay
    prof = LinkProfile(delay_s=0.05, bandwidth_bps=4000)
    _, out = _collect(prof, [bytes(50)] * 10)
    times = [t for t, _ in out]
    assert times[0] >= 0.15 - 0.005
    assert times[-1] >= 10 * 0.1 + 0.05 - 0.005
    assert times == sorted(times)


def test_time_scale_shrinks_the_link() -> None:
    # 20 s of delay at 0.005 wall s per s: due after 0.1 s. Load only delays a frame, so the
    # upper bound is half the unscaled delay (no busy machine takes 100 times as long).
    _, out = _collect(LinkProfile(delay_s=20.0), [b"x"], scale=0.005)
    assert 0.1 - 0.005 <= out[0][0] < 10.0


def test_presets_and_bad_values() -> None:
    assert PRESETS["acoustic-400"].delay_s == pytest.approx(1000 / 1500)
    # 5.29 s round trip + solve: 5.4 s in substeps, longer than a sample: whole samples
    assert PRESETS["acoustic-400"].lead_ms(200, 1000) == 6000
    assert PRESETS["ideal"].lead_ms(200, 1000) == 200


def test_a_lead_is_substeps_up_to_a_sample_and_whole_samples_beyond() -> None:
    from stmpc.model.link import lead_for
    assert lead_for(1.0, 200, 1000) == 200  # at least one substep
    assert lead_for(601.0, 200, 1000) == 800
    assert lead_for(1000.0, 200, 1000) == 1000
    assert lead_for(1000.5, 200, 1000) == 2000  # 1.2 s of substeps: two samples
    assert lead_for(4400.0, 200, 1000) == 5000
    assert parse_link(None, 0.3).loss == 0.3
    with pytest.raises(ValueError, match="unknown link preset"):
        parse_link("carrier-pigeon")
    with pytest.raises(ValueError, match="loss"):
        LinkProfile(loss=1.0)


def test_the_adaptive_lead_is_whole_samples_beyond_one_even_from_a_starting_lead_that_is_not(
        ) -> None:
    from stmpc.model.scenario import load_scenario
    from stmpc.vehicle_sim.runner import VehicleOptions, VehicleRunner
    s = load_scenario("seed")  # 1 s samples, 0.2 s substeps
    r = VehicleRunner(s, VehicleOptions(seed=0, realtime=True, lead_ms=4400),
                      lambda m, f: None, key=None)
    r._measured(4.1, lead_s=4.4)  # in time: the lead may not grow from what was measured...
    assert r.vehicle.lead_ms == 5000  # ...but 4.4 s is not whole samples: 5 s
    r._measured(0.3, lead_s=5.0)
    r._measured(0.3, lead_s=5.0)
    assert r.vehicle.lead_ms % 1000 == 0 or r.vehicle.lead_ms <= 1000
    fast = VehicleRunner(s, VehicleOptions(seed=0, realtime=True, lead_ms=200),
                         lambda m, f: None, key=None)
    fast._measured(0.5)  # a round trip under a sample: substeps
    assert fast.vehicle.lead_ms == 800  # 0.5 s + 2 x 0.125 s of variation, in substeps
