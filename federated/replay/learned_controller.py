"""A learned driver model as a ``sim.sumo.controllers.Controller``: the model drives in SUMO.

The engine calls :meth:`LearnedController.command` once per step with the state of all
followers the controller drives; their features are stacked into one ``(n, d)`` matrix
and the model predicts for all of them in one call. ``sim`` never imports this module:
the replay hands an instance to the engine like any other controller.

Presets (:mod:`federated.model.features`):

- ``dynamic`` (target ``next_accel``): the model predicts the acceleration â over the
  coming step from the state at its start (gap, Δv, v, leader acceleration, ...), the
  same pairing as its training rows (y[k] = (v[k+1] − v[k])/dt from the state at k). The
  command is v(t+dt) = max(v + â·dt, 0).
- ``paper`` (target ``speed``): a static map leader speed → own speed, trained on rows
  (v_L[k], v[k]). The command is f(v_L(t+dt)) with v_L(t+dt) = v_L + a_L·dt, the
  leader's speed at the end of the step (its acceleration is held over the step). The
  map ignores the gap, so closed-loop it drifts in gap: the replay reports that.

GP fast path. A GP's posterior mean is m(z) + σ_o²·Σ_j exp(−½‖a − a_j‖²)·α_j (RBF kernel) with
α = (K + σ²I)⁻¹(t − m(Z)) fixed once the model is conditioned, z = (x − c)/s the fixed
standardisation, a = z/l and a_j the conditioning inputs scaled the same way. Writing
a = x∘w − b (w = 1/(s∘l), b = c∘w) and expanding the square, every exponent and the
linear prior mean are linear in the design row [x, x∘x, 1]:

    −½‖a − a_j‖² = x·(w∘(a_j + b)) + (x∘x)·(−½ w∘w) + (−b·a_j − ½‖a_j‖² − ½‖b‖²)

(the kernel's expansion, :meth:`federated.model.gp.kernels.RBFCross.design`; the mean's affine
coefficients, :meth:`federated.model.gp.means.Mean.affine`).
So at construction the adapter builds one (2d+1, M) matrix B of exponents and one
(2d+1,) vector of the prior mean in raw units, and a step is: fill the design rows X of
the n followers into a reused buffer, one product X·B, one in-place exp, one mat-vec
with α (t_s·σ_o² and, for the dynamic preset, dt folded in) and one with the mean
vector: about fifteen numpy calls a step, whatever n. At replay sizes (n ≤ 8, M ≤ 512)
numpy's per-call overhead, not arithmetic, is the cost, and torch's dispatch overhead is
larger still (``benchmarks/bench_replay.py`` measures the adapter, the model's own
``predict`` and a torch version: about 13, 33 and 80 µs for 8 followers). The expansion loses nothing that
matters: the exponent is a difference of terms of size ‖a‖², exact to ~1e-15·‖a‖².
Other models use their own batched ``predict``: those that are not GPs, a GP under a fixed
mean (its law and c_r: :mod:`federated.model.gp.means`), a GP whose kernel has no design
expansion or whose mean is not affine.

``bind`` is the same computation on the engine's record arrays (the protocol of
``sim.sumo.controllers.LinearACC.bind``): no FollowerState and no output copies per step.
The engine currently binds only LinearACC; dispatching on ``bind`` for any controller
that drives a whole platoon would let it bind this one too (measured: ~0.35× → ~0.5× the
bound LinearACC's rate, ``benchmarks/bench_replay.py``).
"""
from __future__ import annotations

from math import isfinite

import numpy as np

from sim.config.arguments import ArgumentError
from sim.sumo.controllers import FollowerState

from federated.model.gp.lockstep import Lockstep


STATE_COLUMNS = ("gap", "dv", "speed", "leader_speed", "leader_accel", "accel")


class _GPDesign:
    """Posterior mean of a conditioned GP from design rows [x, x∘x, 1] (see the module docstring)."""

    @classmethod
    def of(cls, model) -> "_GPDesign | None":
        """The folded path of ``model``, or None: a GP whose prediction is its posterior mean (no fixed
        mean), of a kernel that expands in design rows (``CrossKernel.design``) and an affine mean."""
        if not hasattr(model, "predictor") or not getattr(getattr(model, "prior", None), "identity", False):
            return None
        predictor = model.predictor()  # holds α = (K + σ²I)⁻¹(t − m(Z)) and the kernel against Z, computed once
        if predictor.cross.design is None or predictor.affine_mean is None:
            return None
        return cls(model.features, predictor)

    def __init__(self, features, predictor):
        centers = np.asarray(features.centers, dtype=np.float64)
        scales = np.asarray(features.scales, dtype=np.float64)
        exponents, factor = predictor.cross.design(centers, scales)  # k(z(x), Z) = factor·exp(X·B)
        self.exponents = exponents  # contiguous: exp runs on a contiguous block
        d = exponents.shape[0] // 2
        # t_c + t_s·m(z), m(z) = w₀ + Σ w_d (x_d − c_d)/s_d: linear in the design row too
        w0, w = predictor.affine_mean
        mean = np.zeros(2 * d + 1)
        mean[2 * d] = float(features.target_center)
        mean_w = w / scales
        mean[:d] = features.target_scale * mean_w
        mean[2 * d] += features.target_scale * (w0 - float(centers @ mean_w))
        self.mean = mean
        self.alpha = predictor.alpha * factor * features.target_scale
        self._scaled: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def weights(self, scale: float = 1.0, plus_column: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(scale·α, scale·mean vector + 1 at ``plus_column``), cached per (scale, column)."""
        key = (scale, plus_column)
        cached = self._scaled.get(key)
        if cached is None:
            mean = self.mean * scale
            if plus_column is not None:
                mean[plus_column] += 1.0
            cached = self._scaled[key] = (self.alpha * scale, mean)
        return cached

    def __call__(self, design: np.ndarray, scale: float = 1.0, plus_column: int | None = None) -> np.ndarray:
        """scale·prediction (+ design column ``plus_column``) for the design rows.

        ``scale`` and the added column are folded into cached copies of α and the mean
        vector, so neither costs a numpy call per step.
        """
        alpha, mean = self.weights(scale, plus_column)
        kernel = design @ self.exponents
        np.exp(kernel, out=kernel)
        y = kernel @ alpha
        y += design @ mean
        return y


class LearnedController:
    """Drives followers with a learned model (see the module docstring).

    ``model``: a driver model (:mod:`federated.model.driver_model` interface: ``features`` and a
    batched ``predict(x_raw)``). ``fast``: use the folded GP path when the model is a GP.
    After each step, ``accel`` holds the acceleration applied over it (m/s²).

    Two entry points give the same numbers: ``command(FollowerState, dt)`` (the
    controller protocol) and ``bind(gap, speed, accel, dt) -> advance(k)``, the engine's
    record-array hot path with the signature of ``sim.sumo.controllers.LinearACC.bind``: no
    FollowerState per step, results written straight into row k+1 of the records.
    """

    def __init__(self, model, fast: bool = True):
        self.model = model
        self.features = model.features
        self.dynamic = bool(self.features.dynamic)
        if not self.dynamic and self.features.target != "speed":
            raise ArgumentError("model", f"a learned controller cannot drive with target {self.features.target!r}")
        unknown = [name for name in self.features.inputs if name not in STATE_COLUMNS]
        if unknown:
            raise ArgumentError("model", f"reads feature(s) {unknown} that a follower state does not provide")
        self._inputs = tuple(self.features.inputs)
        self._dim = len(self._inputs)
        self._speed_column = self._inputs.index("speed") if "speed" in self._inputs else None
        self._gp = _GPDesign.of(model) if fast else None
        self._design: dict[int, np.ndarray] = {}  # n -> reused (n, 2d+1) buffer, last column 1
        self.accel: np.ndarray = np.zeros(0)

    def reset(self, state: FollowerState) -> None:
        self.accel = np.asarray(state.accel, dtype=np.float64).copy()

    def _rows(self, n: int) -> np.ndarray:
        rows = self._design.get(n)
        if rows is None:
            rows = self._design[n] = np.ones((n, 2 * self._dim + 1))
        return rows

    def _fill(self, rows: np.ndarray, dt: float, gap, speed, leader_speed, leader_accel, accel) -> np.ndarray:
        """Design rows [x, x∘x, 1] from the state arrays (any (n,) views), in place."""
        d = self._dim
        _fill_inputs(rows, self._inputs, self.dynamic, dt, gap, speed, leader_speed, leader_accel, accel)
        np.square(rows[:, :d], out=rows[:, d:2 * d])
        return rows

    def design(self, state: FollowerState, dt: float) -> np.ndarray:
        """Design rows [x, x∘x, 1] (n, 2d+1) of the followers; x the raw model inputs.

        The buffer is reused by the next call: copy it to keep it.
        """
        return self._fill(self._rows(state.speed.shape[0]), dt, state.gap, state.speed, state.leader_speed,
                          state.leader_accel, state.accel)

    def _unclipped(self, rows: np.ndarray, speed: np.ndarray, dt: float) -> np.ndarray:
        """Next speeds before the v ≥ 0 clip, a fresh array: v + â·dt (dynamic) or f(v_L(t+dt))."""
        if not self.dynamic:
            return self._predict_rows(rows)
        if self._gp is not None:  # dt folded into the weights; the speed input column adds v
            y = self._gp(rows, dt, self._speed_column)
            if self._speed_column is None:
                y += speed
            return y
        y = self._predict_rows(rows) * dt
        y += speed
        return y

    def _predict_rows(self, rows: np.ndarray) -> np.ndarray:
        if self._gp is not None:
            return self._gp(rows)
        return np.asarray(self.model.predict(rows[:, : self._dim].copy()), dtype=np.float64)

    def predict(self, state: FollowerState, dt: float) -> np.ndarray:
        """The model's raw prediction for every follower: â (m/s²) or v(t+dt) (m/s)."""
        return self._predict_rows(self.design(state, dt))

    def command(self, state: FollowerState, dt: float) -> np.ndarray:
        speed = state.speed
        new_speed = self._unclipped(self.design(state, dt), speed, dt)
        np.maximum(new_speed, 0.0, out=new_speed)
        accel = new_speed - speed
        accel /= dt
        self.accel = accel
        return new_speed

    def bind(self, gap: np.ndarray, speed: np.ndarray, accel: np.ndarray, dt: float):
        """``command`` on the engine's records in place: ``advance(k)`` reads row k and writes row k+1.

        ``gap`` (T, n); ``speed``, ``accel`` (T, n+1), column 0 the vehicle ahead of the
        first follower (this controller drives the whole platoon). Writes columns 1.. of
        row k+1 of ``speed`` and ``accel`` and points ``accel`` of the controller at them.
        A model other than the folded GP that returns a non-finite command raises
        ``FloatingPointError`` naming the step (the GP cannot, from finite states).
        """
        steps, n = gap.shape
        if speed.shape != (steps, n + 1) or accel.shape != speed.shape:
            raise ValueError(f"bind: speed/accel must be {(steps, n + 1)} for a gap record of {gap.shape}, "
                             f"got {speed.shape}, {accel.shape}")
        rows = self._rows(n)
        own_speed, ahead_speed = speed[:, 1:], speed[:, :-1]
        own_accel, ahead_accel = accel[:, 1:], accel[:, :-1]
        inv_dt = 1.0 / dt
        maximum, subtract, multiply, square, exp, dot = np.maximum, np.subtract, np.multiply, np.square, np.exp, np.dot

        def write(k: int, y: np.ndarray) -> None:
            out_v, out_a = own_speed[k + 1], own_accel[k + 1]
            maximum(y, 0.0, out=out_v)
            subtract(out_v, own_speed[k], out=out_a)
            multiply(out_a, inv_dt, out=out_a)
            self.accel = out_a

        if self._gp is None or not self.dynamic:
            def advance(k: int) -> None:
                v = own_speed[k]
                self._fill(rows, dt, gap[k], v, ahead_speed[k], ahead_accel[k], own_accel[k])
                y = self._unclipped(rows, v, dt)
                # two scalar reads instead of isfinite(y).all(): argmin/argmax land on a NaN first
                if not (isfinite(y[y.argmin()]) and isfinite(y[y.argmax()])):
                    raise FloatingPointError(f"learned controller: non-finite speed command at t={k * dt:.2f} s")
                write(k, y)

            return advance

        # The GP dynamic path, specialised: the record view of every input column, dt and
        # the +v folded into α and the mean once. No finiteness test: with finite states
        # (the engine's records) every exponent is ≤ 0, so each kernel value is in [0, 1]
        # and the command is a finite sum.
        d = self._dim
        columns = {"gap": gap, "speed": own_speed, "leader_speed": ahead_speed, "leader_accel": ahead_accel,
                   "accel": own_accel}
        plain = [(j, columns[name]) for j, name in enumerate(self._inputs) if name != "dv"]
        dv = [j for j, name in enumerate(self._inputs) if name == "dv"]
        exponents = self._gp.exponents
        self._gp(rows[:1], dt, self._speed_column)  # builds the scaled α and mean for this dt
        alpha, mean = self._gp._scaled[(dt, self._speed_column)]
        plus_speed = self._speed_column is None
        x, x2 = rows[:, :d], rows[:, d:2 * d]

        def advance_gp(k: int) -> None:
            for j, source in plain:
                rows[:, j] = source[k]
            for j in dv:
                subtract(ahead_speed[k], own_speed[k], out=rows[:, j])
            square(x, out=x2)
            kernel = dot(rows, exponents)
            exp(kernel, out=kernel)
            y = dot(kernel, alpha)
            y += dot(rows, mean)
            v, out_v, out_a = own_speed[k], own_speed[k + 1], own_accel[k + 1]
            if plus_speed:
                y += v
            maximum(y, 0.0, out=out_v)
            subtract(out_v, v, out=out_a)
            multiply(out_a, inv_dt, out=out_a)
            self.accel = out_a

        return advance_gp


def _fill_inputs(rows: np.ndarray, inputs: tuple[str, ...], dynamic: bool, dt: float, gap, speed, leader_speed,
                leader_accel, accel) -> None:
    """Columns 0..d−1 of ``rows`` (…, ≥ d): the model inputs from the state arrays (shaped as
    ``rows[..., 0]``), in place. Column assignments: cheaper than np.stack."""
    if not dynamic:  # paper preset: the leader's speed at the end of the step, v_L + a_L·dt
        leader_speed = leader_speed + leader_accel * dt
    for j, name in enumerate(inputs):
        if name == "dv":
            np.subtract(leader_speed, speed, out=rows[..., j])
        elif name == "gap":
            rows[..., j] = gap
        elif name == "speed":
            rows[..., j] = speed
        elif name == "leader_speed":
            rows[..., j] = leader_speed
        elif name == "leader_accel":
            rows[..., j] = leader_accel
        else:
            rows[..., j] = accel


def _fill_blocks(rows: np.ndarray, inputs: tuple[str, ...], dynamic: bool, state: FollowerState, ix: np.ndarray,
                 dt: float) -> np.ndarray:
    """:func:`_fill_inputs` of the followers ``ix`` (P, r) into the (P, r, ·) rows; returns their speeds (P, r)."""
    speed = state.speed[ix]
    _fill_inputs(rows, inputs, dynamic, dt, state.gap[ix], speed, state.leader_speed[ix], state.leader_accel[ix],
                state.accel[ix])
    return speed


class _LockstepBlocks:
    """P learned models that are not plain GPs (a law as the prior mean, ...), of one preset and
    inputs, each driving r followers: their means in one :class:`~federated.model.gp.lockstep.Lockstep`
    call a step (each block bit-identical to the model's own ``predict``), then
    :meth:`LearnedController._unclipped`'s arithmetic."""

    def __init__(self, controllers: list[LearnedController], followers: np.ndarray):
        first = controllers[0]
        self.followers = followers
        self.inputs, self.dynamic, self.dim = first._inputs, first.dynamic, first._dim
        self.lockstep = Lockstep([c.model for c in controllers])
        self.rows = np.empty((*followers.shape, self.dim))

    def next_speeds(self, state: FollowerState, dt: float) -> np.ndarray:
        speed = _fill_blocks(self.rows, self.inputs, self.dynamic, state, self.followers, dt)
        y = self.lockstep.predict(self.rows.reshape(-1, self.dim)).reshape(self.followers.shape)
        if not self.dynamic:
            return y
        y = y * dt
        y += speed
        return y


class _DesignStack:
    """P plain-GP controllers of one kind (inputs, preset, design and conditioning size), each
    driving r followers, stepped as one: (P, r, 2d+1) design rows times the (P, 2d+1, M)
    exponent matrices, one exp, two stacked mat-vecs. numpy runs each block's product as
    the 2-D one :class:`_GPDesign` makes for the model alone (measured bit-identical, r = 1
    and 8), so every command is the model's own."""

    def __init__(self, controllers: list[LearnedController], followers: np.ndarray):
        first = controllers[0]
        self.followers = followers  # (P, r): the follower indices each model drives
        self.inputs, self.dynamic, self.dim = first._inputs, first.dynamic, first._dim
        self.speed_column = first._speed_column
        self.exponents = np.ascontiguousarray(np.stack([c._gp.exponents for c in controllers]))
        self.designs = [c._gp for c in controllers]
        self.rows = np.ones((*followers.shape, 2 * self.dim + 1))
        self._weights: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def _stacked_weights(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        cached = self._weights.get(dt)
        if cached is None:
            scale, plus = (dt, self.speed_column) if self.dynamic else (1.0, None)
            pairs = [gp.weights(scale, plus) for gp in self.designs]
            cached = self._weights[dt] = (np.stack([a for a, _ in pairs])[:, :, None],
                                          np.stack([m for _, m in pairs])[:, :, None])
        return cached

    def next_speeds(self, state: FollowerState, dt: float) -> np.ndarray:
        """(P, r) speeds at the end of the step before the v ≥ 0 clip (LearnedController._unclipped)."""
        rows, d = self.rows, self.dim
        speed = _fill_blocks(rows, self.inputs, self.dynamic, state, self.followers, dt)
        np.square(rows[:, :, :d], out=rows[:, :, d:2 * d])
        alpha, mean = self._stacked_weights(dt)
        kernel = np.matmul(rows, self.exponents)
        np.exp(kernel, out=kernel)
        y = np.matmul(kernel, alpha)
        y += np.matmul(rows, mean)
        y = y[:, :, 0]
        if self.dynamic and self.speed_column is None:
            y += speed
        return y


class LearnedFleet:
    """Drives many followers, each with its own learned model: e.g. every (vehicle, method) of
    a replay side by side (:func:`sim.sumo.engine.simulate_platoons`).

    ``models[b]`` drives the next ``block_sizes[b]`` followers (default 1 each; a platoon of
    copies of one model is one block). Plain GP models of one kind with blocks of one size
    step as a stack (:class:`_DesignStack`), the other learned models of one kind as one
    :class:`~federated.model.gp.lockstep.Lockstep` (:class:`_LockstepBlocks`). Each block's commands and ``accel`` are those of
    ``LearnedController(models[b])`` driving that block alone.
    """

    def __init__(self, models, block_sizes=None, fast: bool = True):
        models = list(models)
        sizes = [1] * len(models) if block_sizes is None else [int(n) for n in block_sizes]
        if len(sizes) != len(models):
            raise ValueError(f"LearnedFleet: {len(models)} models but {len(sizes)} block sizes")
        built: dict[int, LearnedController] = {}  # one adapter per model object, however many blocks
        kinds: dict[tuple, list[tuple[LearnedController, range]]] = {}
        start = 0
        for model, size in zip(models, sizes):
            ctrl = built.get(id(model))
            if ctrl is None:
                ctrl = built[id(model)] = LearnedController(model, fast)
            block = range(start, start + size)
            start += size
            shape = None if ctrl._gp is None else ctrl._gp.exponents.shape
            kinds.setdefault((ctrl._inputs, ctrl.dynamic, shape, size), []).append((ctrl, block))
        self.size = start
        self._stacks = [(_DesignStack if key[2] is not None else _LockstepBlocks)(
            [c for c, _ in members], np.asarray([list(b) for _, b in members])) for key, members in kinds.items()]
        self.accel: np.ndarray = np.zeros(0)

    def reset(self, state: FollowerState) -> None:
        if state.speed.shape != (self.size,):
            raise ValueError(f"LearnedFleet drives {self.size} followers, not {state.speed.shape[0]}")
        self.accel = np.asarray(state.accel, dtype=np.float64).copy()

    def command(self, state: FollowerState, dt: float) -> np.ndarray:
        new_speed = np.empty(state.speed.shape)
        for stack in self._stacks:
            new_speed[stack.followers] = stack.next_speeds(state, dt)
        np.maximum(new_speed, 0.0, out=new_speed)
        accel = new_speed - state.speed
        accel /= dt
        self.accel = accel
        return new_speed
