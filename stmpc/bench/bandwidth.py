"""`stmpc bench bandwidth`: each policy through the real two-process system, recorded.

Every run is :func:`stmpc.demo.run_demo` with recording on: the vehicle, the controller and the
recorder as processes over Zenoh on loopback, in simulated time (lockstep), signed frames. The
figures come from the recording, not from the nodes' counters:

* bytes: the sum of the recorded payload lengths, both directions;
* messages: recorded frames, both directions;
* bytes_per_s: bytes / (samples x sample period), i.e. per second of the vehicle's run;
* solves: the controller's OCP solves (computation happens whether or not the link delivers);
* cost: the closed-loop cost of the run (eq. 8's integrand summed over the run);
* dry_sample_share: vehicle samples at which its buffer ran dry / samples;
* recorded_equals_published: in every run, the recorded frames per direction equal the frames
  the nodes handed to Zenoh (after the link emulator's drops).

Medians over the seeds 0..N-1; ``ratio_to_periodic`` divides by the periodic policy's medians.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from stmpc.logs.channels import TO_CONTROLLER, TO_VEHICLE
from stmpc.logs.reader import read_recording
from stmpc.model.link import parse_link
from stmpc.model.scenario import Scenario, load_scenario

__all__ = ["DEFAULT_POLICIES", "RunFigures", "bar_chart", "run_bandwidth_bench"]

DEFAULT_POLICIES = ("periodic", "periodic-dual", "seed", "structured", "tube", "fixed", "event")
BASELINE = "periodic"
CHECKS = ("bound_checks", "bound_exceedances", "truth_bound_checks", "truth_bound_exceedances",
          "lyapunov_checks", "lyapunov_violations", "plan_desync_checks", "plan_desyncs")


@dataclass(frozen=True)
class RunFigures:
    """One recorded run."""

    policy: str
    seed: int
    samples: int
    solves: int
    messages: int
    bytes: int
    bytes_to_vehicle: int
    bytes_to_controller: int
    bytes_per_s: float
    cost: float
    in_terminal_set: bool
    dry_samples: int
    recorded_equals_published: bool
    recorded_messages: dict[str, int]
    published_messages: dict[str, int]
    wall_s: float
    mcap: str
    link_dropped: int = 0
    # the certificate, checked from the two processes' reports (stmpc.simulate.check_reported)
    bound_checks: int = 0
    bound_exceedances: int = 0
    truth_bound_checks: int = 0
    truth_bound_exceedances: int = 0
    lyapunov_checks: int = 0
    lyapunov_violations: int = 0
    plan_desync_checks: int = 0  # plans whose nominal was compared on the two sides
    plan_desyncs: int = 0  # of them, apart by more than 1e-9 (stmpc.simulate.check_desyncs)


REALTIME_SCALE = 0.1  # wall seconds per simulated second for runs over a non-ideal link


def _one_run(scenario: Scenario, policy: str, seed: int, link: str | None, loss: float,
             rec_dir: Path) -> RunFigures:
    from stmpc.demo import DemoConfig, run_demo

    t0 = time.monotonic()
    # A link with delay or a bandwidth cap only means something on a clock: run those in
    # real time (time-scaled, the link scaled with it); the ideal link runs in lockstep.
    realtime = not parse_link(link).ideal
    summary = run_demo(DemoConfig(scenario=scenario.name, policy=policy, seed=seed, record=True,
                                  out_dir=str(rec_dir), link=link, loss=loss, realtime=realtime,
                                  time_scale=REALTIME_SCALE))
    if not summary.get("mcap"):
        raise RuntimeError("the demo made no recording (is logs.recorder importable?)")
    rec = read_recording(summary["mcap"])
    recorded = {TO_VEHICLE: rec.count(TO_VEHICLE), TO_CONTROLLER: rec.count(TO_CONTROLLER)}
    published = {TO_VEHICLE: int(summary["published_to_vehicle"]),
                 TO_CONTROLLER: int(summary["published_to_controller"])}
    samples = int(summary["samples"])
    total = rec.bytes()
    return RunFigures(
        policy=policy, seed=seed, samples=samples, solves=int(summary["solves"]),
        messages=recorded[TO_VEHICLE] + recorded[TO_CONTROLLER], bytes=total,
        bytes_to_vehicle=rec.bytes(TO_VEHICLE), bytes_to_controller=rec.bytes(TO_CONTROLLER),
        bytes_per_s=total / (samples * scenario.dt) if samples else float("nan"),
        cost=float(summary["cost"]), in_terminal_set=bool(summary["in_terminal_set"]),
        dry_samples=int(summary["dry_samples"]),
        link_dropped=int(summary.get("link_dropped", 0)),
        recorded_equals_published=recorded == published and rec.complete,
        recorded_messages=recorded, published_messages=published,
        wall_s=time.monotonic() - t0, mcap=str(summary["mcap"]),
        **{k: int(summary[k]) for k in CHECKS},
    )


def _median(values: list[float]) -> float:
    m = statistics.median(values)
    return int(m) if float(m).is_integer() else round(float(m), 4)


def _ratio(a: float, b: float | None) -> float | None:
    return round(a / b, 4) if b else None


def run_bandwidth_bench(scenario: Scenario | str, seeds: int, link: str | None = None,
                        loss: float = 0.0, policies: list[str] | None = None,
                        out_dir: str | Path = "runs/bench",
                        progress: Callable[[str], None] | None = None,
                        run: Callable[..., RunFigures] = _one_run) -> dict[str, Any]:
    """Run every policy on seeds 0..seeds-1 and return the issue's JSON object.

    ``progress(text)`` is called after each run (stmpc.progress.stepper draws the bar).
    Also writes ``bandwidth.json`` (the object plus every run) and ``bandwidth.png`` (bar
    chart) to ``out_dir``; the recordings go to ``out_dir/recordings-<link>/``.
    """
    s = load_scenario(scenario) if isinstance(scenario, str) else scenario
    if seeds < 1:
        raise ValueError("seeds must be >= 1")
    names = list(policies) if policies else list(DEFAULT_POLICIES)
    out = Path(out_dir)
    tag = (link or "ideal") + (f"-loss{loss:g}" if loss else "")
    rec_dir = out / f"recordings-{tag}"
    t0 = time.monotonic()
    runs: dict[str, list[RunFigures]] = {}
    for name in names:
        for seed in range(seeds):
            runs.setdefault(name, []).append(run(s, name, seed, link, loss, rec_dir))
            if progress is not None:
                progress(f"{name} seed {seed}")
    result = _summarise(s.name, seeds, runs, link, loss)
    result["wall_s"] = round(time.monotonic() - t0, 2)
    out.mkdir(parents=True, exist_ok=True)
    result["chart"] = bar_chart(result, out / "bandwidth.png")
    details = {**result, "runs": {n: [asdict(r) for r in rs] for n, rs in runs.items()}}
    (out / "bandwidth.json").write_text(json.dumps(details, indent=1) + "\n")
    return result


def _summarise(scenario: str, seeds: int, runs: dict[str, list[RunFigures]], link: str | None,
               loss: float) -> dict[str, Any]:
    medians = {
        name: {
            "solves": _median([r.solves for r in rs]),
            "messages": _median([r.messages for r in rs]),
            "bytes": _median([r.bytes for r in rs]),
            "bytes_per_s": _median([r.bytes_per_s for r in rs]),
            "cost": _median([r.cost for r in rs]),
        }
        for name, rs in runs.items()
    }
    base = medians.get(BASELINE)
    policies: dict[str, Any] = {}
    for name, rs in runs.items():
        med = medians[name]
        policies[name] = {
            "median": med,
            "in_terminal_set": sum(r.in_terminal_set for r in rs),
            "ratio_to_periodic": {
                "solves": _ratio(med["solves"], base["solves"] if base else None),
                "bytes": _ratio(med["bytes"], base["bytes"] if base else None),
            },
            "recorded_equals_published": all(r.recorded_equals_published for r in rs),
            # frames the emulated link lost (sent, never delivered): not in the bytes above
            "link_dropped": _median([r.link_dropped for r in rs]),
            "dry_sample_share": _median([r.dry_samples / r.samples if r.samples else 0.0
                                         for r in rs]),
            **{k: sum(getattr(r, k) for r in rs) for k in CHECKS},  # over every run
        }
    realtime = not parse_link(link).ideal
    return {"scenario": scenario, "seeds": seeds, "link": link, "loss": loss,
            "clock": f"real time x{REALTIME_SCALE}" if realtime else "lockstep",
            "policies": policies}


def bar_chart(result: dict[str, Any], path: str | Path) -> str:
    """Median bytes (both directions) and OCP solves per policy, side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["policies"])
    med = [result["policies"][n]["median"] for n in names]
    colors = ["tab:red" if n == BASELINE else "tab:green" for n in names]
    fig, (ax_b, ax_s) = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    x = range(len(names))
    bars = ax_b.bar(x, [m["bytes"] for m in med], color=colors)
    base = result["policies"].get(BASELINE)
    if base is not None:
        ax_b.axhline(0.3 * base["median"]["bytes"], color="0.4", lw=0.9, ls="--", zorder=0,
                     label="0.3 x periodic (target)")
        ax_b.legend(frameon=False, fontsize=8, loc="upper right")
    for b, m, n in zip(bars, med, names, strict=True):
        ratio = result["policies"][n]["ratio_to_periodic"]["bytes"]
        extra = f"\n{ratio:.2f} x" if ratio is not None and n != BASELINE else ""
        ax_b.annotate(f"{m['bytes']:g} B\n{m['bytes_per_s']:.1f} B/s{extra}",
                      (b.get_x() + b.get_width() / 2, b.get_height()), ha="center",
                      va="bottom", fontsize=7, xytext=(0, 2), textcoords="offset points",
                      bbox={"fc": "white", "ec": "none", "pad": 0.5, "alpha": 0.85})
    ax_b.set_ylabel("bytes, both directions (median)")
    ax_b.set_title("Recorded bytes per run")
    bars = ax_s.bar(x, [m["solves"] for m in med], color=colors)
    for b, m in zip(bars, med, strict=True):
        ax_s.annotate(f"{m['solves']:g}", (b.get_x() + b.get_width() / 2, b.get_height()),
                      ha="center", va="bottom", fontsize=8, xytext=(0, 2),
                      textcoords="offset points")
    ax_s.set_ylabel("OCP solves (median)")
    ax_s.set_title("OCP solves per run")
    for ax in (ax_b, ax_s):
        ax.set_xticks(list(x), names, rotation=20, ha="right")
        ax.margins(y=0.18)
        ax.grid(True, axis="y", alpha=0.3)
        ax.spines[["top", "right"]].set_visible(False)
    link = result.get("link") or "ideal link"
    loss = f", loss {result['loss']:g}" if result.get("loss") else ""
    seeds = f"seeds 0..{result['seeds'] - 1}"
    fig.suptitle(f"stmpc bench bandwidth: scenario {result['scenario']}, {seeds}"
                 f", {link}{loss}, signed MAVLink 2 frames", fontsize=10)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return str(path)
