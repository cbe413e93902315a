"""Delay-aware control: predictor feedback over the measured loop delay (realtime and its twin).

In a sampled loop whose actuator outputs reach the plant a delay d after the state was
sampled, the law computed at x(t_k) acts on the plant over [t_k + d, t_{k+1} + d]. The
boundary layer of the smooth sign(z_n) has a gain of about 10/epsilon per second, and gain x
delay must stay below a limit of order one, so a realtime loop cannot keep the lockstep
epsilon unless it removes the delay or compensates it (docs/results.md, "Delay tolerance").

``StatePredictor`` compensates it (predictor feedback, Krstic's delay compensation): it
propagates the sampled state over the loop delay with the plant's known structure (eq. 1:
x_i' = x_{i+1} + phi_i^T theta_hat, and x_n' = phi_0 + phi_n^T theta_hat + sum_i b_i beta_i
u_i) and the inputs in flight, and the law is computed at the predicted state with the
reference at t_k + d. The unknown input term uses the controller's own virtual controls: with
the ideal kappa of (32), sum_i b_i beta_i(x) u_i equals alpha (eq. 31, stuck actuators
included), so the input acting at time tau is the alpha of the newest sample j with
t_j + d <= tau. This needs no model of the hysteresis, the failures or b, and it improves as
kappa_hat adapts; theta_hat stands for theta.

``LoopDelay`` estimates d from the plant's report of when each actuator's output arrived
(/plant/inputs): the largest of the actuators' smoothed delays (the predictor's horizon), and
the largest mean + 4 mean deviations (what the boundary layer is sized for: ``layer_factor``).
"""
from __future__ import annotations

import math
from collections import deque

import sympy as sp

from hyst_adaptive.core.config import Scenario
from hyst_adaptive.core.expressions import state_symbols

__all__ = ["StatePredictor", "LoopDelay"]


class StatePredictor:
    """x(t_k + d) from x(t_k) and the virtual controls alpha of the last samples."""

    #: integration steps per control period (the prediction spans at most a few periods)
    STEPS_PER_PERIOD = 4
    #: samples of alpha kept: enough for a delay of HISTORY periods
    HISTORY = 64

    def __init__(self, scenario: Scenario):
        plant = scenario.plant
        n, p = plant.n, plant.p
        xs = state_symbols(n)
        th = [sp.Symbol(f"theta_hat{j}", real=True) for j in range(1, p + 1)]
        a = sp.Symbol("alpha", real=True)
        rhs = []
        for i in range(n):
            phi_th = (sp.Matrix(plant.phi_expr[i]).T * sp.Matrix(th))[0]
            rhs.append(xs[i + 1] + phi_th if i < n - 1
                       else plant.phi0_expr + phi_th + a)          # eq. (1) with eq. (31)
        self._f = sp.lambdify([*xs, *th, a], rhs, modules="math", cse=True)
        self.dt = scenario.simulation.dt
        self.history: deque = deque(maxlen=self.HISTORY)       # (t_j, alpha_j), oldest first
        #: the input gain g of the prediction (sum b_i beta_i u_i = g alpha), learned on line
        self.gain = 1.0

    #: normalized-LMS step of the input gain estimate (per sample)
    GAIN_STEP = 0.05

    def record(self, t: float, alpha: float) -> None:
        """The virtual control computed for the sample taken at t."""
        if math.isfinite(alpha):
            self.history.append((t, alpha))

    def learn(self, x_prev, t_prev: float, x_now, t_now: float, d: float, theta_hat) -> None:
        """Compare the model's one-step prediction of x_n with the state measured at t_now and
        correct the input gain g (sum b_i beta_i u_i = g alpha; g = 1 with the ideal kappa of
        (32), but kappa_hat need not converge), by normalized LMS on the input's integral."""
        h = t_now - t_prev
        if not (h > 0 and self.history):
            return
        pred, area = self._propagate(x_prev, t_prev, h, d, theta_hat, self.gain)
        if area == 0.0:
            return
        e = float(x_now[-1]) - pred[-1]
        g = self.gain + self.GAIN_STEP * e * area / (area * area + 1e-12)
        if math.isfinite(g):
            self.gain = min(max(g, 0.1), 10.0)

    def _alpha_at(self, tau: float, d: float) -> float:
        for tj, aj in reversed(self.history):
            if tj + d <= tau:
                return aj
        return self.history[0][1] if self.history else 0.0

    def predict(self, x, t: float, d: float, theta_hat) -> list[float]:
        """x at t + d (RK4 with the input of each instant held, STEPS_PER_PERIOD per dt)."""
        if d <= 0:
            return [float(v) for v in x]
        return self._propagate(x, t, d, d, theta_hat, self.gain)[0]

    def _propagate(self, x, t: float, span: float, d: float, theta_hat, gain: float):
        """x over [t, t + span] with the inputs applied d after their samples; also the
        integral of the input (g = 1) over the span."""
        x = [float(v) for v in x]
        steps = max(1, int(math.ceil(span / self.dt * self.STEPS_PER_PERIOD - 1e-9)))
        h = span / steps
        f, th = self._f, list(theta_hat)
        n = len(x)
        tau = t
        area = 0.0
        for _ in range(steps):
            a = self._alpha_at(tau + h / 2, d)       # the input is piecewise constant in time
            area += a * h
            a *= gain
            k1 = f(*x, *th, a)
            k2 = f(*[x[i] + h / 2 * k1[i] for i in range(n)], *th, a)
            k3 = f(*[x[i] + h / 2 * k2[i] for i in range(n)], *th, a)
            k4 = f(*[x[i] + h * k3[i] for i in range(n)], *th, a)
            x = [x[i] + h / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(n)]
            tau += h
        return x, area


class LoopDelay:
    """The loop delay (state sampled -> output applied at the plant) as the plant reports it.

    ``observe(i, sample_t, arrival_t)``: actuator i's output answering the state sampled at
    ``sample_t`` reached the plant at ``arrival_t``. Each actuator's delay is smoothed
    exponentially (time constant ``SMOOTHING`` samples); ``delay`` is the largest of them.
    ``tick(t)``: the plant's report for its tick at t is complete; ``late`` is then True when an
    actuator's output for the previous tick's state had not reached the plant by t (a missed
    deadline, as analysis/deadlines.py counts it)."""

    SMOOTHING = 20

    #: the layer's delay is the mean plus this many mean deviations (as TCP's retransmission
    #: timeout is srtt + 4 rttvar): a loop whose median delay is 1 ms can have a p99 of 5 ms
    SPREAD_WEIGHT = 4.0
    #: time constant [samples] of the mean deviation: slower than the mean, so the layer
    #: follows the loop's jitter, not each late output (20 moved it ~100 times a second)
    SPREAD_SMOOTHING = 200

    def __init__(self, m: int, initial: float = 0.0):
        self.per_actuator = [initial] * m
        #: per actuator: the smoothed mean deviation |d - mean| of the delay
        self.spread = [0.0] * m
        self._seen = [None] * m
        #: per actuator: the newest sample whose output has reached the plant (-inf: none yet)
        self.in_force = [-math.inf] * m
        self.late = False
        self.late_ticks = 0
        self._prev_tick = None

    def observe(self, i: int, sample_t: float, arrival_t: float) -> None:
        if sample_t == self._seen[i] or not (math.isfinite(sample_t)
                                             and math.isfinite(arrival_t)):
            return
        self._seen[i] = sample_t
        self.in_force[i] = max(self.in_force[i], sample_t)
        d = max(0.0, arrival_t - sample_t)
        prev = self.per_actuator[i]
        self.per_actuator[i] = prev + (d - prev) / self.SMOOTHING
        self.spread[i] += (abs(d - prev) - self.spread[i]) / self.SPREAD_SMOOTHING

    def tick(self, t: float) -> bool:
        prev, self._prev_tick = self._prev_tick, t
        if prev is None or t <= prev:
            return self.late
        # 1 us of slack: stamps that went through nanosecond integers and back
        self.late = any(f < prev - 1e-6 for f in self.in_force)
        self.late_ticks += self.late
        return self.late

    @property
    def delay(self) -> float:
        return max(self.per_actuator) if self.per_actuator else 0.0

    @property
    def upper(self) -> float:
        """The delay the boundary layer is sized for: mean + SPREAD_WEIGHT mean deviations, the
        largest over the actuators."""
        w = self.SPREAD_WEIGHT
        return max((d + w * s for d, s in zip(self.per_actuator, self.spread)), default=0.0)


#: The loop delay a boundary layer of width epsilon tolerates, per unit of epsilon [s], without
#: and with the predictor: the layer is widened to epsilon = max(epsilon0, d / COVERED_DELAY).
#: Measured on paper_stuck in the twin with a constant loop delay (bench/delay_tolerance.py,
#: docs/results.md "Delay tolerance"): without the predictor tanh eps = 0.02 tracks up to
#: 1.5 ms, 0.03 to 2 ms, 0.04 to 3 ms, 0.06 to 4 ms, 0.08 to 6 ms (d / eps <= 0.067-0.075) and
#: chatters beyond; with it, 0.02 to 4 ms, 0.03 and 0.04 to 6 ms. A layer that grows in
#: proportion has no step for a jittery delay to flip across (a fixed step at 1.2 ms flipped
#: the layer between 0.02 and 0.04 in realtime runs at 1 kHz: TV(u_c) 60-200/s).
COVERED_DELAY = {False: 0.07, True: 0.15}
#: A widened layer narrows back only once the delay asks for a quarter less than it has.
NARROW_BELOW = 0.75


def layer_factor(delay: float, epsilon0: float, predictor: bool = False) -> float:
    """The factor on the scenario's epsilon for a loop delay: epsilon = max(epsilon0,
    delay / COVERED_DELAY[predictor])."""
    return max(1.0, delay / (COVERED_DELAY[bool(predictor)] * epsilon0))


class DelayCompensation:
    """The controller's answer to one sample when its outputs reach the plant late.

    ``response(x, t, h, state, safe_command)``: the law (27) and update (28) computed at the
    state predicted for t + d (d = ``loop.delay``), with the reference at t + d, under the link
    state's policy (core.links ``controller_response``); also the tracking errors z of the
    measured sample (x(t), y_r(t)), which is what the recording carries. With d = 0 it is the
    plain law at the sample, exactly as in lockstep."""

    #: the layer is widened (or narrowed back) only when the factor changes by more than this
    HYSTERESIS = 0.25

    def __init__(self, scenario: Scenario, controller, reference, initial_delay: float = 0.0,
                 on_layer=None):
        cfg = scenario.controller.delay
        self.ctrl = controller
        self.ref = reference
        self.predict = cfg.predictor
        self.widen = cfg.widen_layer
        self.freeze_when_late = cfg.freeze_when_late
        #: samples whose adaptation was skipped because an output was late (freeze_when_late)
        self.frozen_late = 0
        self.predictor = StatePredictor(scenario)
        self.loop = LoopDelay(scenario.m, initial_delay)
        self.n = scenario.n
        self.epsilon0 = scenario.controller.sign.epsilon
        self.factor = 1.0
        #: ``on_layer(epsilon, delay)`` when the boundary layer changes (the node logs it)
        self.on_layer = on_layer
        self._prev = None                  # (x, t) of the previous sample

    def _layer(self, d: float) -> None:
        if not self.widen:
            return
        f = layer_factor(d, self.epsilon0, self.predict)
        if f <= self.factor * (1 + self.HYSTERESIS):
            # narrower only once the delay asks for a quarter less (NARROW_BELOW): a delay that
            # wanders must not move the layer back and forth, each move a jump in the command
            f = layer_factor(d / NARROW_BELOW, self.epsilon0, self.predict)
            if f >= self.factor * (1 - self.HYSTERESIS):
                return
        if f != self.factor:
            self.factor = f
            self.ctrl.set_epsilon(self.epsilon0 * f)
            if self.on_layer is not None:
                self.on_layer(self.epsilon0 * f, d)

    def response(self, x, t: float, h: float, state: str, safe_command):
        from hyst_adaptive.core.links import controller_response
        if self.freeze_when_late and self.loop.late and state == "fresh":
            # the law still acts; the update (28) waits until the outputs are on time again,
            # as on a held input: a late output means the plant did not get what the update
            # assumes it got
            state = "held"
            self.frozen_late += 1
        d = self.loop.delay
        self._layer(self.loop.upper)
        if not self.predict:
            d = 0.0
        if d > 0 and self._prev is not None:
            self.predictor.learn(self._prev[0], self._prev[1], x, t, d, self.ctrl.theta_hat_list)
        self._prev = (list(x), t)
        if d > 0:
            xp = self.predictor.predict(x, t, d, self.ctrl.theta_hat_list)
            s, uc = controller_response(self.ctrl, xp, state, self.ref(t + d), h, safe_command)
            r = self.ref(t)
            z = self.ctrl.tracking_errors(x, r)
        else:
            r = self.ref(t)
            s, uc = controller_response(self.ctrl, x, state, r, h, safe_command)
            z = s.z
        self.predictor.record(t, s.alpha)
        return s, uc, r, z
