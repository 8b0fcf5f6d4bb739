"""Recorded stretches predicted under the PID that produced them: exact on a noise-free plant
the model knows, batched as one by one, open loop as the free simulation; and MSGP trained on
them with PILCO-PID's model structure."""

from __future__ import annotations

import numpy as np
import pyro
import torch

from policies.pid import PIDController, PIDStructure, pid_feedback
from sysid.closed_loop import LinearFeedback
from sysid.gp import GPPosterior
from sysid.msgp import MSGP
from sysid.narx import GPNARX
from sysid.recorded_loops import Segment, policy_memories, segment_loops
from sysid.simulate import Predictive, free_simulation

F64 = torch.float64
LIMIT = 1.0
DT = 0.1
# y_{t+1} = 1.05 y_t - 0.1 y_{t-1} + 0.3 u_t + 0.05 u_{t-1}: unstable without control
DYNAMICS = torch.tensor([[1.05, -0.1, 0.3, 0.05]], dtype=F64)
PID = PIDStructure(1, 1, (("Kp", 0, 0), ("Ki", 0, 1), ("Kd", 0, 2)))


def known_model() -> GPNARX:
    """A GP-NARX that is the plant: the linear part exact, the GP and the noise negligible."""
    model = GPNARX(2, 2, target="output", linear=True)
    points = 3
    model.posterior = GPPosterior(
        inducing=torch.zeros(points, 4, dtype=F64), beta=torch.zeros(1, points, dtype=F64),
        precision=torch.zeros(1, points, points, dtype=F64),
        lengthscale=torch.ones(1, 4, dtype=F64), variance=torch.full((1,), 1e-14, dtype=F64),
        noise=torch.full((1,), 1e-14, dtype=F64),
    )  # fmt: skip
    model.linear_part, model.bias = DYNAMICS.clone(), torch.zeros(1, dtype=F64)
    return model


def pid_recording(
    gains: list[float], steps: int, noise: float = 0.0, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """The plant from rest at ``y = 1`` under the clipped PID, its outputs measured with
    ``noise``: inputs and outputs ``(steps, 1)``."""
    rng = np.random.default_rng(seed)
    controller = PIDController(PID, np.array(gains), DT, (0,))
    x = [1.0, 1.0]
    u_prev = 0.0
    us, ys = [], []
    for t in range(steps):
        y = x[-1] + noise * rng.standard_normal()
        u = float(np.clip(controller(t * DT, np.array([y]))[0], -LIMIT, LIMIT))
        us.append(u)
        ys.append(y)
        x.append(float(DYNAMICS[0] @ torch.tensor([x[-1], x[-2], u, u_prev], dtype=F64)))
        u_prev = u
    return torch.tensor(us, dtype=F64)[:, None], torch.tensor(ys, dtype=F64)[:, None]


def constant_pid(gains: list[float]) -> LinearFeedback:
    """The PID as a feedback that is the same at every step (a zero goal)."""
    return pid_feedback(PID, torch.tensor(gains, dtype=F64), (0,), 1, DT,
                        torch.zeros(1, dtype=F64), torch.tensor([LIMIT], dtype=F64))  # fmt: skip


def stretch(
    u: torch.Tensor, y: torch.Tensor, start: int, length: int, policy: LinearFeedback
) -> Segment:
    """The stretch of ``length`` samples from ``start``, its PID's memory from the outputs
    before it (``L = 2``)."""
    lag = 2
    return (u[start : start + length], y[start : start + length], policy,
            policy_memories(policy, y[: start + lag - 1])[-1])  # fmt: skip


def predict(model: GPNARX, segments: list[Segment]) -> list[Predictive]:
    assert model.posterior is not None
    zero = torch.zeros(1, dtype=F64)
    return segment_loops(model.step(), segments, 2, 2, feedback_noise=model.posterior.noise,
                         output_noise=zero, init_var=zero)  # fmt: skip


def test_a_model_that_is_the_plant_predicts_each_stretch_exactly_under_its_pid() -> None:
    """Stretches from the start and from mid-recording, of two PIDs whose first commands
    saturate, in one batch: the prediction is the recording to rounding. The PID's memory
    (last error, integral) is rebuilt from the recorded outputs; started from zero instead,
    the mid-recording stretch misses."""
    model = known_model()
    first, second = [1.5, 0.4, 0.2], [2.5, 0.8, 0.1]
    runs = [(pid_recording(g, 40), constant_pid(g)) for g in (first, second)]
    # the first commands saturate: the clip is in the loop
    assert float(runs[1][0][0].abs().max()) == LIMIT
    segments = [stretch(u, y, start, 20, p) for (u, y), p in runs for start in (0, 13)]
    predictions = predict(model, segments)
    for (_, y, _, _), prediction in zip(segments, predictions, strict=True):
        torch.testing.assert_close(prediction.mean, y, rtol=0, atol=1e-9)
        assert float(prediction.var.max()) < 1e-9
    # one by one: the same to rounding
    for segment, batched in zip(segments, predictions, strict=True):
        alone = predict(model, [segment])[0]
        torch.testing.assert_close(alone.mean, batched.mean, rtol=1e-12, atol=1e-12)
    # MSGP cuts the same stretches (window 18: starts 0, 18 and the last, 20) with the same
    # memories, from one pass over each recording
    cut = MSGP(2, 2, window=18).segments([r for r, _ in runs], [p for _, p in runs])
    assert len(cut) == 6
    for (u_cut, _, _, memory_cut), start in zip(cut[:3], (0, 18, 20), strict=True):
        _, _, _, memory_then = stretch(*runs[0][0], start, 20, runs[0][1])
        assert memory_cut is not None and memory_then is not None
        torch.testing.assert_close(memory_cut, memory_then, rtol=0, atol=0)
        assert torch.equal(u_cut, runs[0][0][0][start : start + 20])
    u, y, policy, memory = segments[1]
    assert memory is not None and float(memory.abs().max()) > 1e-3
    forgotten = predict(model, [(u, y, policy, torch.zeros_like(memory))])[0]
    assert float((forgotten.mean - y).abs().max()) > 1e-3


def test_an_open_loop_stretch_in_a_batch_replays_its_commands() -> None:
    """Without a policy, a stretch batched beside closed-loop ones is the free simulation
    over its recorded inputs (a fitted GP-NARX, so the GP's moments count)."""
    gen = torch.Generator().manual_seed(3)
    u = torch.randn(60, 1, generator=gen, dtype=F64).clamp(-LIMIT, LIMIT)
    y = torch.zeros(60, 1, dtype=F64)
    for t in range(2, 60):
        regressor = torch.cat([y[t - 1], y[t - 2], u[t - 1], u[t - 2]])
        y[t] = 0.6 * torch.tanh(DYNAMICS[0] @ regressor) + 0.01 * torch.randn(1, generator=gen)
    model = GPNARX(2, 2, num_inducing=20, num_steps=30)
    model.fit([(u, y)])
    assert model.posterior is not None
    closed = pid_recording([1.5, 0.4, 0.2], 30)
    segments = [
        (u[:30], y[:30], None, None),
        stretch(*closed, 0, 30, constant_pid([1.5, 0.4, 0.2])),
    ]
    batched = predict(model, segments)[0]
    zero = torch.zeros(1, dtype=F64)
    free = free_simulation(model.step(), u[:30], y[:2], 2, 2,
                           feedback_noise=model.posterior.noise, output_noise=zero)  # fmt: skip
    torch.testing.assert_close(batched.mean, free.mean, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(batched.var, free.var, rtol=1e-9, atol=1e-11)


def test_msgp_with_pilco_structure_trains_on_pid_stretches_in_physical_units() -> None:
    """PILCO-PID's GP-NARX structure (change targets, linear part, standardized) and
    20-step stretches of noisy PID recordings and a white-noise one: the closed-loop loss
    falls, validation reports both candidates, and the GP-NARX in units it hands to the
    policy search has the trained model's one-step moments."""
    pyro.set_rng_seed(4)
    gains = ([1.5, 0.4, 0.2], [2.5, 0.8, 0.1], [1.0, 0.2, 0.3], [2.0, 0.5, 0.2])
    runs = [pid_recording(g, 60, noise=0.01, seed=i) for i, g in enumerate(gains)]
    policies = [constant_pid(g) for g in gains]
    gen = torch.Generator().manual_seed(9)
    u = torch.randn(60, 1, generator=gen, dtype=F64).clamp(-LIMIT, LIMIT) * 0.3
    y = torch.zeros(60, 1, dtype=F64)
    for t in range(2, 60):
        y[t] = DYNAMICS[0] @ torch.cat([y[t - 1], y[t - 2], u[t - 1], u[t - 2]])
    recordings = [(u, y + 0.01 * torch.randn(60, 1, generator=gen, dtype=F64)), *runs]
    options = {"target": "change", "linear": True, "standardize": True}
    model = MSGP(2, 2, num_inducing=15, num_steps=20, init_steps=40, window=20,
                 narx_options=options, check_every=5, patience=4)  # fmt: skip
    seen: dict[str, float] = {}
    losses = model.fit(recordings, policies=[None, *policies],
                       callback=lambda step, metrics: seen.update(metrics))  # fmt: skip
    assert all(np.isfinite(losses))
    assert {"validation_rmse_gp_narx", "validation_rmse_start"} <= set(seen)
    assert model.fit_note is not None and "validation chose" in model.fit_note
    if model.selected == "msgp":
        final = losses[-model.selected_steps :] if model.selected_steps else losses
        assert final[-1] < final[0]
    narx = model.as_narx()
    assert narx.posterior is not None
    mean = torch.tensor([[0.3, 0.2, -0.1, 0.05]], dtype=F64)
    cov = torch.diag(torch.tensor([1e-3, 2e-3, 1e-3, 1e-3], dtype=F64))[None]
    if model.selected == "msgp":
        with torch.no_grad():
            want = model.step()(mean, cov)
        process, _ = model.noises()
        torch.testing.assert_close(narx.posterior.noise, process.detach())
    else:
        want = model.narx.step()(mean, cov)  # type: ignore[union-attr]
    for got, expected in zip(narx.step()(mean, cov), want, strict=True):
        torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-12)
    # the model is what it saves
    again = MSGP(2, 2, narx_options=options, window=20)
    again.load_state_tensors(model.state_tensors(), 4, 1)
    again.selected = model.selected
    u0, y0 = runs[0]
    torch.testing.assert_close(again.simulate(u0, y0[:2], policy=policies[0]).mean,
                               model.simulate(u0, y0[:2], policy=policies[0]).mean)  # fmt: skip
