"""The tube and structured decisions evaluate many intervals, switch samples and substeps
at once (numpy rows); the reference below is the one-at-a-time computation they replaced,
kept to show the arrays give the same bits: on seeded random inputs, and on every decision
of real in-process runs (both rules, with and without a lead, kinematic and lagged)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from stmpc.controller.policies import (
    LagState,
    StructuredRule,
    TrajectoryFlags,
    TriggerContext,
    TriggerDecision,
    TubeRule,
    lag_errors,
    stage_costs,
)
from stmpc.model.feedback import scales
from stmpc.model.kinematics import path_error
from stmpc.model.scenario import Scenario, load_scenario
from stmpc.simulate import run_inprocess


class _Reference:
    """The previous methods, verbatim: one m, one sample, one piece at a time."""

    def deviation_bounds(self, inputs: np.ndarray, m: int, h_s: float | None = None,
                         a: float | None = None, lag_e0: tuple[float, float] | None = None,
                         b0: tuple[float, float] = (0.0, 0.0)
                         ) -> tuple[np.ndarray, np.ndarray]:
        """(b_pos, b_heading) at j = 0..m pieces of h_s seconds (default one sample) after
        the measurement, inputs piecewise constant per piece; shape (m + 1,) each.
        ``a``: the bound on ||alpha - c_p|| (default alpha_bar). ``lag_e0``: a lagged
        vehicle's (planar, yaw) ||nu - inputs[0]|| at the start (theory 4.7; None:
        kinematic): its velocity error then adds to the residual, E_i exp(-t / tau) in piece
        i, with E_{i+1} = E_i exp(-h / tau) + |inputs[i+1] - inputs[i]|; the error left
        after the last piece is ``self.last_lag_end``. ``b0``: the error at the start (position,
        heading), carried as it is (open loop: nothing contracts it; the heading error's
        turn of the rest of the path is in ``b0``'s own share, see theory 4.7)."""
        s = self.scenario
        a = s.alpha_bar if a is None else a
        dt = s.dt if h_s is None else h_s
        speed = np.linalg.norm(inputs[:m, :2], axis=1)
        b_heading = a * dt * np.arange(m + 1)
        u = np.linspace(0.0, 1.0, self._QUAD + 1)
        run_to = np.concatenate([[0.0], np.cumsum(speed * dt)])
        # d[j, i, :]: distance still to run, from a point inside piece i to the end of
        # piece j-1 (j = 1..m, i < j); the integrand sqrt(1 + d^2) per piece, trapezoid.
        j = np.arange(1, m + 1)[:, None, None]
        i = np.arange(m)[None, :, None]
        d = (run_to[j] - run_to[i + 1]) + speed[i] * dt * (1.0 - u[None, None, :])
        y = np.sqrt(1.0 + d * d)
        per_piece = np.trapezoid(y, dx=dt / self._QUAD, axis=2)
        below = np.arange(m)[None, :] < np.arange(1, m + 1)[:, None]
        per_piece = np.where(below, per_piece, 0.0)
        b_pos = np.concatenate([[0.0], a * per_piece.sum(axis=1)])
        if lag_e0 is not None:
            tau = self.lag_tau
            ep, ew = lag_errors(inputs[:m], lag_e0, dt, tau)
            # E exp(-t / tau) times |1| (planar) or the distance still to run (yaw: the
            # heading error turns the rest of the path): positive, decreasing and convex in
            # t, so the trapezoid bounds each product
            wgt = np.exp(-u * dt / tau)[None, None, :]
            lag_piece = (ep[None, :] * np.trapezoid(np.broadcast_to(wgt, d.shape),
                                                    dx=dt / self._QUAD, axis=2)
                         + ew[None, :] * np.trapezoid(wgt * d, dx=dt / self._QUAD, axis=2))
            b_pos[1:] += np.where(below, lag_piece, 0.0).sum(axis=1)
            b_heading[1:] += np.cumsum(ew * tau * (1.0 - math.exp(-dt / tau)))
            decay = math.exp(-dt / tau)
            self.last_lag_end = ((float(ep[-1]) * decay, float(ew[-1]) * decay) if m
                                 else lag_e0)
        if b0[0] or b0[1]:
            # a heading error at the start turns every planned displacement after it
            b_pos = b_pos + b0[0] + b0[1] * run_to[: m + 1]
            b_heading = b_heading + b0[1]
        return b_pos, b_heading

    def _bounds_since_measurement(self, ctx: TriggerContext) -> tuple[np.ndarray, np.ndarray]:
        """b_pos, b_heading m samples after the measurement (m = 0..N), over the lead's
        inputs and then the plan's, on a substep grid when there is a lead."""
        s = self.scenario
        n = len(ctx.inputs)
        a = ctx.residual_at(n)
        lagged = ctx.velocity0 is not None and self.lag_tau > 0

        def e0(first: np.ndarray) -> tuple[float, float] | None:
            if not lagged or not len(first):
                return None
            d = first[0] - np.asarray(ctx.velocity0, dtype=float)
            return (float(math.hypot(d[0], d[1])) + ctx.velocity0_error,
                    abs(float(d[2])) + ctx.velocity0_error)

        if ctx.lead_s == 0.0:
            return self.deviation_bounds(ctx.inputs, n, a=a, lag_e0=e0(ctx.inputs),
                                         b0=ctx.measurement_error)
        h = s.dt / s.disturbance.substeps
        per = s.disturbance.substeps
        lead_pieces = [np.repeat(u[None, :], round(d / h), axis=0)
                       for d, u in zip(ctx.lead_durations_s, ctx.lead_inputs, strict=True)]
        fine = np.vstack([*lead_pieces, np.repeat(ctx.inputs, per, axis=0)])
        bp, bh = self.deviation_bounds(fine, n * per, h, a=a, lag_e0=e0(fine),
                                       b0=ctx.measurement_error)
        # index m: m samples after this measurement, i.e. at the next measurement (which
        # comes lead_s before plan time m dt)
        idx = np.arange(n + 1) * per
        return bp[idx], bh[idx]

    def _local_region(self, e: np.ndarray, bp: float, bh: float) -> np.ndarray:
        """Worst ||x_hat_k + e - x_d|| over admissible e, NaN where outside the local region."""
        s = self.scenario
        worst = np.hypot(np.linalg.norm(e[:, :2], axis=1) + bp, np.abs(e[:, 2]) + bh)
        ok = (worst <= s.ocp.local_set_radius) & (
            s.ocp.local_gain[2] * (np.abs(e[:, 2]) + bh) <= s.limits.yaw_rate_max_radps
        )
        return np.where(ok, worst, np.nan)

    def _choose(self, ctx: TriggerContext, b_pos: np.ndarray, b_head: np.ndarray,
                beta: np.ndarray | None, flags: TrajectoryFlags,
                cand: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                ) -> TriggerDecision:
        """The largest m whose rotated candidate (section 4.4 (b)) is feasible and costs at
        most Psi S(m') more than the plan, for every m' <= m, under deviation bounds b_pos,
        b_head (and the joint bound beta on ||(e_pos, e_heading)||, if given) at the samples
        since the measurement."""
        s = self.scenario
        n = len(ctx.inputs)
        lead_s = ctx.lead_s
        min_m = max(1, math.ceil(lead_s / s.dt - 1e-9))
        q = np.array(s.ocp.state_weights)
        p = np.diag(s.P)
        e_hat = path_error(ctx.states, self._target)
        costs = stage_costs(ctx)
        energy = np.sum(p * e_hat * e_hat, axis=1)  # E(x_hat_k)
        tail = np.concatenate([np.cumsum(costs[::-1])[::-1], [0.0]]) + energy[n]  # T_k
        speed = np.linalg.norm(ctx.inputs[:, :2], axis=1)
        run = np.concatenate([[0.0], np.cumsum(speed * s.dt)])
        plan_t = np.arange(n + 1) * s.dt
        planar_max = min(s.limits.surge_max_mps, s.limits.sway_max_mps)
        weighted = s.dt * q * e_hat[:-1]
        prefix = np.vstack([np.zeros((1, 3)), np.cumsum(weighted, axis=0)])  # sum_{k<j}
        m_ok = 0
        promise = None
        switch = None
        certified: list[tuple[int, float, int]] = []
        c = np.asarray(ctx.current, dtype=float)
        r_w = np.array(s.ocp.input_weights)
        ff_cc = float(c @ (r_w * c))  # c^T R c (R rotation-invariant: r1 = r2)
        ff_rc = float(np.max(s.ocp.local_gain)) * float(np.linalg.norm(r_w * c))
        for m in range(min_m, n + 1):
            # The next measurement comes m samples after this one, lead_s before plan time
            # m dt; from it the next plan is predicted over the lead with these same
            # (unrotated) inputs, so a heading error turns into position error meanwhile.
            if cand is not None:  # the candidate's start: bounds given (a tracked next lead)
                bp, bh, bj = float(cand[0][m]), float(cand[1][m]), float(cand[2][m])
            else:
                bh = float(b_head[m])
                lead_run = float(run[m] - np.interp(m * s.dt - lead_s, plan_t, run))
                bp = float(b_pos[m]) + bh * lead_run
                bj = math.inf if beta is None else float(beta[m]) + bh * lead_run
            bh = min(bh, bj)
            bp = min(bp, bj)
            kf = np.arange(m, n + 1)
            worst = self._local_region(e_hat[kf], bp, bh)
            worst = np.minimum(worst, np.linalg.norm(e_hat[kf], axis=1) + bj)  # NaN stays
            steps = n + m - kf
            reach = worst * self.contraction**steps <= self.terminal_radius
            # no planned speed over the rotation's limit in [m, k): k up to the first one
            over = np.flatnonzero(speed[m:] > planar_max + 1e-12)
            rotated_ok = kf <= (m + int(over[0]) if len(over) else n)
            valid = reach & rotated_ok  # NaN compares False
            if not np.any(valid):
                break
            g = prefix[kf] - prefix[m] + p * e_hat[kf]
            w_xy = (kf - m) * s.dt * max(q[0], q[1]) + max(p[0], p[1])
            w_h = (kf - m) * s.dt * q[2] + p[2]
            extra = 2 * (bp * np.linalg.norm(g[:, :2], axis=1) + bh * np.abs(g[:, 2]))
            extra += w_xy * bp * bp + w_h * bh * bh
            if beta is not None:  # the joint bound: max over ||e|| <= bj
                joint = 2 * bj * np.linalg.norm(g, axis=1) + np.maximum(w_xy, w_h) * bj * bj
                extra = np.minimum(extra, joint)
            extra += energy[kf] - tail[kf]
            # with a current fed forward the local law pays for it every sample: u = R^T
            # (-K e - c) adds dt (2 e^T K R c + c^T R c) to each stage beyond Assumption 2's
            # decrease (theory 4.5); ||e|| <= worst contraction^j along the tail
            if ff_cc > 0:
                js = np.arange(n)[None, :]
                live = js < steps[:, None]
                geo = np.where(live, self.contraction ** js, 0.0).sum(axis=1)
                extra += s.dt * (2 * ff_rc * np.nan_to_num(worst, nan=0.0) * geo
                                 + ff_cc * live.sum(axis=1))
            masked = np.where(valid, extra, np.inf)
            best = float(np.min(masked))
            best_kf = int(kf[int(np.argmin(masked))])
            gained = float(np.sum(costs[:m]))
            if best > s.trigger.psi * gained:
                break
            if abs(float(e_hat[m, 2])) + bh >= math.pi:
                break  # the heading error may re-wrap by t_{n+1}: J* may jump (theory 6)
            m_ok = m
            promise = gained - best
            switch = best_kf
            certified.append((m, promise, switch))
        m = max(m_ok, min_m)
        send = min(m + s.trigger.reserve_samples, n)
        # beta(j dt) for j samples since the measurement (what the vehicle can observe)
        # (with a lead, one lead past t_{n+1} too: a 'xi_f by t_{n+1}' answer keeps the plan)
        last = min(n, m + (min_m if lead_s > 0 else 0)) + 1
        hyp = np.hypot(b_pos[:last], b_head[:last])
        if beta is not None:
            hyp = np.minimum(hyp, beta[:last])
        bound = tuple(float(v) for v in hyp)
        return TriggerDecision(m, send, promise, flags, bound_m=bound, certified=tuple(certified),
                               switch_sample=switch if promise is not None else None)


    def tube(self, inputs: np.ndarray, residuals: list[float],
             b0: tuple[float, float, float], lag0: LagState | None = None) -> np.ndarray:
        """The recursion of the class docstring over ``inputs`` (one per sample, tracked),
        residual bound ``residuals[i]`` in sample i, from b0: shape (len * substeps + 1, 3).

        ``lag0`` (a lagged vehicle, theory 4.7): the velocity error carried into the first
        sample; the command the vehicle applies in sample i is the plan's u_i within eta_i
        (the rotation by the heading error and the feedback), so its step at the sample's
        start is at most ||u_i - u_{i-1}|| + eta_i + eta_{i-1}, and the error E_i after it
        adds E_i exp(-t / tau) to the residual over the sample. The state after the last
        sample is ``self.last_lag``."""
        s = self.scenario
        lim = s.limits
        dt = s.dt
        k3 = self.gain[2]
        k = self.gain[0]
        n = len(inputs)
        per = self.substeps
        planar_max = min(lim.surge_max_mps, lim.sway_max_mps)
        fr, tau, one_minus_q, zsinc, zc = self._grid
        dx = tau / (len(one_minus_q) - 1)
        # the residual's integrals depend on the planned speed alone: every sample and
        # substep at once, (n, substeps); rows are the same arithmetic as one at a time
        speeds = np.hypot(inputs[:, 0], inputs[:, 1]) if n else np.zeros(0)
        d = (speeds[:, None] * tau[None, :])[:, :, None] * one_minus_q  # distance to run
        lam = (2 + d * d + np.sqrt(np.maximum((2 + d * d) ** 2 - 4, 0.0))) / 2
        y_p = np.sqrt(1 + d * d)
        y_j = np.sqrt(lam)
        int_p = np.add.reduce(dx[None, :, None] * (y_p[..., 1:] + y_p[..., :-1]) / 2.0, axis=2)
        int_j = np.add.reduce(dx[None, :, None] * (y_j[..., 1:] + y_j[..., :-1]) / 2.0, axis=2)
        lagged = lag0 is not None and self.lag_tau > 0
        if lagged:
            tl = self.lag_tau
            wl = np.exp(-(1.0 - one_minus_q)[None, :] * tau[:, None] / tl)  # (substeps, q)
            # planar error: int exp(-t / tl); yaw-rate error: int exp(-t / tl) D(t), D the
            # distance still to run in the sample (trapezoid: convex, decreasing products)
            lag_pp = np.add.reduce(dx[:, None] * (wl[:, 1:] + wl[:, :-1]) / 2.0, axis=1)
            wd = wl[None, :, :] * d
            lag_pw = np.add.reduce(dx[None, :, None] * (wd[..., 1:] + wd[..., :-1]) / 2.0,
                                   axis=2)
            lag_h = tl * (1.0 - np.exp(-tau / tl))
            decay = math.exp(-dt / tl)
            lag_h_dt = tl * (1.0 - decay)
            st = lag0
        bp, bh, bj = b0
        out = [np.array([[bp, bh, bj]])]
        for i in range(n):
            u = inputs[i]
            v = float(speeds[i])
            w = abs(float(u[2]))
            r = residuals[i]
            rotated = v <= planar_max + 1e-12 and float(np.linalg.norm(u)) <= (
                lim.input_norm_max + 1e-12)
            if rotated:
                s_p, s_h = scales(u, k * bp, k3 * bh, lim)
            else:
                s_p = s_h = 0.0
            a_h = s_h * k3 * bh  # yaw feedback the vehicle is sure to apply (at |e| = b_h)
            # the most yaw feedback it may apply (its own share at a smaller error)
            cap = max(0.0, min(lim.yaw_rate_max_radps,
                               math.sqrt(max(lim.input_norm_max**2 - v * v, 0.0))) - w)
            dw = min(k3 * bh, cap) if rotated else 0.0
            # every substep tau of the sample at once (rows)
            res_p = r * int_p[i]
            res_j = r * int_j[i]
            # the yaw feedback turns the body within the sample; the midpoint rotation
            # cancels its first order at the sample's end (theory 4.5)
            couple = (v * dw * tau * (dt - tau) / 2 + v * dw * dw * dt * dt * tau / 8
                      if rotated else v * bh * tau)
            if lagged:
                # the command's step at this sample's start (theory 4.7): the plan's own
                # step, the change of the pair's rotation (the heading error moves
                # continuously; half the yaw feedback's turn on each side), and the
                # feedback on either side, each at most what the limits leave for it
                fb = min(k * bp, max(0.0, min(math.sqrt(max(
                    lim.input_norm_max**2 - w * w, 0.0)), planar_max) - v)) if rotated else 0.0
                turn = min(st.turn_prev, bh + st.bh_prev) + (st.dw_prev + dw) * dt / 2
                du = u - st.u_prev
                ep = (st.ep + math.hypot(du[0], du[1]) + min(v, st.v_prev) * turn
                      + fb + st.fb_prev)
                ew = st.ew + abs(float(du[2])) + dw + st.dw_prev
                lag_pos = ep * lag_pp + ew * lag_pw[i]
                res_p = res_p + lag_pos
                res_j = res_j + lag_pos + ew * lag_h
                # how far the heading error can move over this sample: the residual, the
                # yaw-rate error, the yaw feedback
                st = LagState(ep * decay, ew * decay, u, v if rotated else math.inf, fb, dw,
                              r * dt + ew * lag_h_dt + dw * dt, bh)
            a = (s_p * self.gain[0] * self.scenario.dt * fr)[:, None]
            sp = np.max(np.sqrt((1 - a * zsinc) ** 2 + (a * zc) ** 2), axis=1)
            nh = bh - a_h * tau + r * tau
            if lagged:
                nh = nh + ew * lag_h
            sh = (bh - a_h * tau) / bh if bh > 0 else np.ones(per)
            rows = np.column_stack([sp * bp + res_p + couple, nh,
                                    np.maximum(sp, sh) * bj + res_j + couple])
            out.append(rows)
            bp, bh, bj = (float(x) for x in rows[-1])
        if lagged:
            self.last_lag = st
        return np.vstack(out)



class _OldStructured(_Reference, StructuredRule):
    pass


class _OldTube(_Reference, TubeRule):
    pass


def _scenario(name: str) -> Scenario:
    """A scenario by name; "seed-0.3s": the seed with a 0.3 s sample (not a power of two, so
    a reordered product would show)."""
    if name == "seed-0.3s":
        s = load_scenario("seed")
        return s.with_overrides(run=dataclasses.replace(s.run, sample_period_s=0.3))
    return load_scenario(name)


def _fields(d: TriggerDecision) -> list[object]:
    return [getattr(d, f.name) for f in dataclasses.fields(d)]


class _Recording:
    """A rule that records every context it decides on (and decides as the rule does)."""

    def __init__(self, rule: StructuredRule) -> None:
        self.rule, self.name, self.dual_mode = rule, rule.name, rule.dual_mode
        self.tracks = getattr(rule, "tracks", False)
        self.contexts: list[TriggerContext] = []

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        self.contexts.append(ctx)
        return self.rule.decide(ctx)


@pytest.mark.parametrize(("name", "rule", "lead_ms"), [
    ("seed", "tube", 0), ("seed", "tube", 200), ("seed", "structured", 200),
    ("gusty", "structured", 200), ("bluerov2", "tube", 400), ("bluerov2", "structured", 0),
])
def test_decisions_of_real_runs_are_the_same_bits(name: str, rule: str, lead_ms: int) -> None:
    s = load_scenario(name)
    new, old = (TubeRule(s), _OldTube(s)) if rule == "tube" else (
        StructuredRule(s), _OldStructured(s))
    rec = _Recording(new)
    run_inprocess(s, rec, 0, lead_ms=lead_ms)
    assert len(rec.contexts) >= 2
    for ctx in rec.contexts:
        assert _fields(new.decide(ctx)) == _fields(old.decide(ctx))


@pytest.mark.parametrize("name", ["seed", "current", "gusty", "bluerov2", "seed-0.3s"])
def test_tube_gives_the_same_bits(name: str) -> None:
    s = _scenario(name)
    new, old = TubeRule(s), _OldTube(s)
    rng = np.random.default_rng(7)
    for t in range(150):
        n = int(rng.integers(0, 31))
        u = rng.uniform(-2, 2, size=(n, 3)) * rng.uniform(0, 1.2)  # inside and outside the box
        res = [float(r) for r in rng.uniform(0, 0.5, size=n)]
        b0 = tuple(float(x) for x in rng.uniform(0, 3, size=3)) if t % 3 else (0.0, 0.0, 0.0)
        lag0 = (LagState.start(rng.uniform(-1, 1, 3), 0.01, float(rng.uniform(0, 0.1)))
                if new.lag_tau > 0 and t % 2 else None)
        assert np.array_equal(new.tube(u, res, b0, lag0), old.tube(u, res, b0, lag0))
        if lag0 is not None:
            assert _lag_fields(new.last_lag) == _lag_fields(old.last_lag)


def _lag_fields(st: LagState | None) -> list[object]:
    assert st is not None
    return [float(x) if np.isscalar(x) else tuple(x) for x in dataclasses.astuple(st)]


@pytest.mark.parametrize("name", ["seed", "bluerov2", "seed-0.3s"])
def test_deviation_bounds_give_the_same_bits(name: str) -> None:
    s = _scenario(name)
    new, old = StructuredRule(s), _OldStructured(s)
    rng = np.random.default_rng(5)
    for t in range(80):
        m = int(rng.integers(0, 60))
        u = rng.uniform(-1, 1, size=(m, 3))
        h = [None, s.dt / 5, s.dt / 2][t % 3]
        lag = (float(rng.uniform(0, 0.2)), float(rng.uniform(0, 0.2))) if (
            new.lag_tau > 0 and t % 2) else None
        b0 = (float(rng.uniform(0, 0.1)), float(rng.uniform(0, 0.1))) if t % 4 else (0.0, 0.0)
        a = float(rng.uniform(0, 0.3))
        want = old.deviation_bounds(u, m, h, a=a, lag_e0=lag, b0=b0)
        assert all(np.array_equal(x, y) for x, y in zip(
            new.deviation_bounds(u, m, h, a=a, lag_e0=lag, b0=b0), want, strict=True))
        at = np.flatnonzero(rng.random(m + 1) < 0.3)
        got = new.deviation_bounds(u, m, h, a=a, lag_e0=lag, b0=b0, at=at)
        assert np.array_equal(got[0], want[0][at]) and np.array_equal(got[1], want[1][at])
        if lag is not None:
            assert new.last_lag_end == old.last_lag_end


@pytest.mark.parametrize("name", ["seed", "current", "seed-0.3s"])
def test_choose_gives_the_same_bits(name: str) -> None:
    """Random plans converging to the target, random bounds (with and without a joint bound,
    a given candidate start, a current fed forward, a lead): the same decision, and the
    decisions are not all alike (the comparison reaches the interesting rows)."""
    s = _scenario(name)
    new, old = StructuredRule(s), _OldStructured(s)
    rng = np.random.default_rng(3)
    n = s.ocp.horizon_samples
    target = np.array(s.run.target_state)
    intervals = set()
    for t in range(120):
        e0 = rng.uniform(-3, 3, 3) * rng.uniform(0, 1)
        decay = rng.uniform(0.6, 0.99) ** np.arange(n + 1)
        states = target + e0 * decay[:, None] + rng.normal(0, 0.01, (n + 1, 3))
        inputs = rng.uniform(-1, 1, (n, 3)) * s.limits.box * rng.uniform(0.1, 1.05)
        lead = rng.uniform(0, 2.5 * s.dt) if t % 4 == 1 else 0.0
        current = rng.uniform(-0.1, 0.1, 3) if t % 3 == 2 else np.zeros(3)
        ctx = TriggerContext(s, states, inputs, 0.0, np.array([lead]) if lead else np.zeros(0),
                             inputs[:1] if lead else np.zeros((0, 3)), current=current)
        scale = 10.0 ** rng.uniform(-4, 0)
        b_pos = np.cumsum(rng.uniform(0, scale, n + 1))
        b_head = np.cumsum(rng.uniform(0, scale, n + 1))
        beta = np.hypot(b_pos, b_head) * rng.uniform(0.5, 1.0) if t % 2 else None
        cand = (b_pos, b_head, np.hypot(b_pos, b_head)) if t % 5 == 3 else None
        got = new._choose(ctx, b_pos, b_head, beta, TrajectoryFlags.NONE, cand=cand)
        want = old._choose(ctx, b_pos, b_head, beta, TrajectoryFlags.NONE, cand=cand)
        assert _fields(got) == _fields(want)
        intervals.add(got.interval_samples)
    assert len(intervals) > 3
