"""The GP's parts as objects (federated.model.gp.kernels, federated.model.gp.means).

Every path of the RBF kernel and of the means gives the numbers of the formulas each path used
to write itself (kept below as the reference, on random inputs), the model files are unchanged,
and a user's kernel (a Matérn 5/2) or mean (a constant-time-headway law; a trained constant) is
one class that trains, federates, predicts and rolls out, through the fallbacks where it gives
no closed form.
"""
from __future__ import annotations

import copy
import io
import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.linalg import blas, lapack

from sim.config.experiment import VehicleClass
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import Follower, simulate

from federated.federation.client import ClientSettings, VehicleClient
from federated.federation.inprocess import run_inprocess
from federated.federation.strategies.fedavg import FedAvg
from federated.model.driver_model import load_model, save_model
from federated.model.evaluation.sampled_rollout import lockstep_track_rollouts, sampled_track_rollouts
from federated.model.features import make_feature_spec, training_pairs
from federated.model.gp.batched_training import Workspace, batchable, sgd_steps_batched
from federated.model.gp.gaussian_process import JITTER, GPPredictor, GPSpec, GPStack, conditioning_indices, scaled_nll
from federated.model.gp.kernels import RBF, Kernel
from federated.model.gp.means import FixedMean, LinearMean, Mean, ZeroMean
from federated.model.gp.training import SGDSettings, sgd_steps
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.physics_mean import LawMean
from federated.model.kinds.physics_model import LAW_INPUTS
from federated.replay.learned_controller import LearnedController, _GPDesign
from tests.numerics import assert_close

DT = 0.1
DTYPE = torch.float64
FS = make_feature_spec("dynamic")  # inputs gap, dv, speed, leader_accel; target the next acceleration
PASSIVE = VehicleClass(name="passive", K=(10.0, 0.01, -0.01), tau=2.5, delta=7.0, a_min=-4.0, a_max=2.5)


# -- the reference: the formulas each path wrote before the kernel and the means were objects ----------
def ref_rbf(z1, z2, log_sigma_o, log_lengthscale):
    a = z1 / torch.exp(log_lengthscale)
    b = z2 / torch.exp(log_lengthscale)
    sq = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * a @ b.T
    return torch.exp(2.0 * log_sigma_o) * torch.exp(-0.5 * sq.clamp_min(0.0))


def ref_prior_mean(z, params):
    w = params.get("mean_weights")
    if w is None:
        return torch.zeros(z.shape[0], dtype=z.dtype)
    return w[0] + z @ w[1:]


def ref_noise_var(params):
    return torch.exp(2.0 * params["log_sigma_eps"]) + JITTER


def ref_scaled_nll(params, z, t):
    n = z.shape[0]
    K = ref_rbf(z, z, params["log_sigma_o"], params["log_lengthscale"])
    K = K + ref_noise_var(params) * torch.eye(n, dtype=z.dtype)
    L = torch.linalg.cholesky(K)
    r = (t - ref_prior_mean(z, params))[:, None]
    alpha = torch.cholesky_solve(r, L)
    return (0.5 * (r * alpha).sum() + torch.log(torch.diagonal(L)).sum() + 0.5 * n * math.log(2.0 * math.pi)) / n


class RefPredictor:
    """GPPredictor as it was: its numpy mean path and its in-place torch mean-and-variance path."""

    def __init__(self, params, cond_z, cond_t):
        self.inv_l = np.exp(-np.asarray(params["log_lengthscale"], dtype=np.float64))
        self.weights = None if "mean_weights" not in params else np.asarray(params["mean_weights"], dtype=np.float64)
        tp = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in params.items()}
        z, t = torch.as_tensor(cond_z, dtype=DTYPE), torch.as_tensor(cond_t, dtype=DTYPE)
        with torch.no_grad():
            K = ref_rbf(z, z, tp["log_sigma_o"], tp["log_lengthscale"]) + ref_noise_var(tp) * torch.eye(z.shape[0], dtype=DTYPE)
            L = torch.linalg.cholesky(K)
            self.alpha = torch.cholesky_solve((t - ref_prior_mean(z, tp))[:, None], L)[:, 0].numpy()
        self.chol = L
        self.noise_var = float(ref_noise_var(tp)[0])
        self.cond_scaled = np.asarray(cond_z, dtype=np.float64) * self.inv_l
        self.cond_sq = (self.cond_scaled**2).sum(-1)
        self.var_o = math.exp(2.0 * float(params["log_sigma_o"][0]))

    def mean(self, z):
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        return np.zeros(z.shape[0]) if self.weights is None else self.weights[0] + z @ self.weights[1:]

    def __call__(self, z):
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        a = z * self.inv_l
        sq = (a * a).sum(-1)[:, None] + self.cond_sq[None, :] - 2.0 * a @ self.cond_scaled.T
        return self.mean(z) + (self.var_o * np.exp(-0.5 * np.maximum(sq, 0.0))) @ self.alpha

    def mean_and_variance(self, z, noise=True):
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        inv_l, cond_t, cond_sq, alpha = (torch.from_numpy(np.ascontiguousarray(a)) for a in
                                         (self.inv_l, self.cond_scaled.T, self.cond_sq, self.alpha))
        with torch.no_grad():
            a = torch.from_numpy(z) * inv_l
            two_ac = (a @ cond_t).mul_(2.0)
            k = ((a * a).sum(-1)[:, None] + cond_sq).sub_(two_ac)
            k.clamp_min_(0.0).mul_(-0.5).exp_().mul_(self.var_o)
            v = torch.linalg.solve_triangular(self.chol, k.T, upper=False)
            latent = v.mul_(v).sum(0).neg_().add_(self.var_o).clamp_min_(0.0).numpy()
            mean = self.mean(z) + (k @ alpha).numpy()
        return mean, latent + self.noise_var if noise else latent


def ref_stack_mean_and_variance(ps, z):
    """GPStack.mean_and_variance as it was (noise=False), batched over the predictors."""
    inv_l = torch.from_numpy(np.stack([p.inv_l for p in ps]))[:, None, :]
    cond_t = torch.from_numpy(np.stack([p.cond_scaled.T for p in ps]))
    cond_sq = torch.from_numpy(np.stack([p.cond_sq for p in ps]))[:, None, :]
    chol, var_o = torch.stack([p.chol for p in ps]), torch.tensor([p.var_o for p in ps], dtype=DTYPE)
    with torch.no_grad():
        a = torch.from_numpy(z) * inv_l
        two_ac = torch.bmm(a, cond_t).mul_(2.0)
        k = ((a * a).sum(-1)[:, :, None] + cond_sq).sub_(two_ac)
        k.clamp_min_(0.0).mul_(-0.5).exp_().mul_(var_o[:, None, None])
        v = torch.linalg.solve_triangular(chol, k.transpose(1, 2), upper=False)
        latent = v.mul_(v).sum(1).neg_().add_(var_o[:, None]).clamp_min_(0.0).numpy()
        return [(p.mean(z[i]) + (k[i] @ torch.from_numpy(p.alpha)).numpy(), latent[i]) for i, p in enumerate(ps)]


def ref_stack_means(ps, z):
    """GPStack.means as it was: numpy, batched, zero weights for a zero mean."""
    d = z.shape[2]
    w = np.stack([np.zeros(d + 1) if p.weights is None else p.weights for p in ps])
    inv_l, cond_t = np.stack([p.inv_l for p in ps])[:, None, :], np.stack([p.cond_scaled.T for p in ps])
    cond_sq, var_o = np.stack([p.cond_sq for p in ps])[:, None, :], np.array([p.var_o for p in ps])[:, None, None]
    a = z * inv_l
    sq = (a * a).sum(-1)[:, :, None] + cond_sq - np.matmul(2.0 * a, cond_t)
    k = var_o * np.exp(-0.5 * np.maximum(sq, 0.0))
    return (w[:, :1] + np.matmul(z, np.ascontiguousarray(w[:, 1:, None]))[:, :, 0]) + \
        np.matmul(k, np.stack([p.alpha for p in ps])[:, :, None])[:, :, 0]


def ref_closed_form(p, z, t):
    """The batched trainer's scaled NLL and closed-form gradient as they were (full-matrix LAPACK/BLAS)."""
    V, b, d = z.shape
    log_so, log_se = p["log_sigma_o"], p["log_sigma_eps"]
    a = z / torch.exp(p["log_lengthscale"])[:, None, :]
    u = log_so - 0.5 * (a * a).sum(-1)
    ones = torch.ones(V, b, 1, dtype=DTYPE)
    C = torch.exp(torch.bmm(torch.cat([a, u[:, :, None], ones], 2), torch.cat([a, ones, u[:, :, None]], 2).transpose(1, 2)))
    noise = torch.exp(2.0 * log_se)
    K = C.clone()
    K.diagonal(dim1=1, dim2=2).add_(noise + JITTER)
    w = p.get("mean_weights")
    r = t if w is None else t - w[:, :1] - torch.bmm(z, w[:, 1:, None])[:, :, 0]
    k_np = K.numpy().copy()
    alpha, loss = np.empty((V, b)), np.empty(V)
    grads = {k: np.empty(tuple(v.shape)) for k, v in p.items()}
    for v in range(V):
        factor = lapack.dpotrf(k_np[v], lower=1)[0]
        alpha[v] = lapack.dpotrs(factor, r[v].numpy(), lower=1)[0]
        loss[v] = (0.5 * float(r[v].numpy() @ alpha[v]) + np.log(np.diag(factor)).sum() + 0.5 * b * math.log(2 * math.pi)) / b
        inv = lapack.dpotri(factor, lower=1)[0]
        inv = np.tril(inv) + np.tril(inv, -1).T
        W = inv - np.outer(alpha[v], alpha[v])
        M = W * C[v].numpy()
        av = a[v].numpy()
        ma = blas.dsymm(1.0, M, np.column_stack([av, np.ones(b)]), side=0, lower=1)
        rows = ma[:, d]
        grads["log_sigma_o"][v] = rows.sum() / b
        grads["log_lengthscale"][v] = ((av * av) * rows[:, None] - av * ma[:, :d]).sum(0) / b
        grads["log_sigma_eps"][v] = float(noise[v, 0]) * np.trace(W) / b
        if w is not None:
            grads["mean_weights"][v] = -np.concatenate([[alpha[v].sum()], alpha[v] @ z[v].numpy()]) / b
    return loss, grads


def ref_design(features, p: RefPredictor):
    """_GPDesign's exponents, mean vector and α as the adapter built them."""
    centers, scales = np.asarray(features.centers, dtype=np.float64), np.asarray(features.scales, dtype=np.float64)
    w = p.inv_l / scales
    b = centers * w
    cond, d = p.cond_scaled, p.cond_scaled.shape[1]
    exponents = np.empty((2 * d + 1, cond.shape[0]))
    exponents[:d] = w[:, None] * (cond + b).T
    exponents[d:2 * d] = (-0.5 * w * w)[:, None]
    exponents[2 * d] = -(cond @ b) - 0.5 * p.cond_sq - 0.5 * float(b @ b)
    mean = np.zeros(2 * d + 1)
    mean[2 * d] = float(features.target_center)
    if p.weights is not None:
        mean_w = p.weights[1:] / scales
        mean[:d] = features.target_scale * mean_w
        mean[2 * d] += features.target_scale * (p.weights[0] - float(centers @ mean_w))
    return exponents, mean, p.alpha * p.var_o * features.target_scale


def random_params(d: int, linear: bool, rng) -> dict[str, np.ndarray]:
    params = {"log_sigma_o": rng.normal(0.0, 0.4, 1), "log_lengthscale": rng.normal(0.3, 0.3, d),
              "log_sigma_eps": rng.normal(-1.5, 0.3, 1)}
    if linear:
        params["mean_weights"] = rng.normal(0.0, 0.5, d + 1)
    return params


# -- every path as it was -----------------------------------------------------------------------
@pytest.mark.parametrize("linear", [False, True], ids=["zero", "linear"])
def test_the_autograd_loss_and_its_gradient_are_todays(linear):
    rng = np.random.default_rng(1)
    z, t = torch.tensor(rng.normal(size=(40, 4))), torch.tensor(rng.normal(size=40))
    raw = random_params(4, linear, rng)
    assert_close(RBF().matrix({k: torch.tensor(v) for k, v in raw.items()}, z, z[:7]).numpy(),
                 ref_rbf(z, z[:7], torch.tensor(raw["log_sigma_o"]), torch.tensor(raw["log_lengthscale"])).numpy())
    grads = []
    for loss_of in (lambda p: scaled_nll(p, z, t, LinearMean() if linear else ZeroMean(), RBF()),
                    lambda p: ref_scaled_nll(p, z, t)):
        params = {k: torch.tensor(v, requires_grad=True) for k, v in raw.items()}
        loss = loss_of(params)
        loss.backward()
        grads.append((float(loss.detach()), {k: v.grad.numpy() for k, v in params.items()}))
    assert_close(grads[0][0], grads[1][0])
    for k in raw:
        assert_close(grads[0][1][k], grads[1][1][k], err_msg=k)


@pytest.mark.parametrize("linear", [False, True], ids=["zero", "linear"])
def test_the_predictor_paths_are_todays(linear):
    rng = np.random.default_rng(2)
    params, cond_z = random_params(5, linear, rng), rng.normal(size=(60, 5))
    cond_t = np.sin(cond_z[:, 0]) + 0.1 * rng.normal(size=60)
    gp, ref = GPPredictor(params, cond_z, cond_t), RefPredictor(params, cond_z, cond_t)
    assert isinstance(gp.gp_mean, LinearMean if linear else ZeroMean)  # the mean the record holds
    z = rng.uniform(-3, 3, (33, 5))
    z[0] = 50.0  # far from the data: k* = 0, the variance clipped at the prior's
    assert_close(gp.alpha, ref.alpha)
    assert_close(gp(z), ref(z))
    for noise in (False, True):
        for got, want in zip(gp.mean_and_variance(z, noise), ref.mean_and_variance(z, noise)):
            assert_close(got, want)
    assert gp.noise_var == pytest.approx(ref.noise_var, rel=1e-12)


@pytest.mark.parametrize("rows", [2, 7, 40])  # 2: below STACK_MIN_ROWS, one predictor at a time
def test_the_stacked_paths_are_todays(rows):
    rng = np.random.default_rng(3)
    data = [(random_params(4, linear, rng), rng.normal(size=(30, 4)), rng.normal(size=30)) for linear in (True, False, True)]
    gps, refs = [GPPredictor(*d) for d in data], [RefPredictor(*d) for d in data]
    z = rng.uniform(-3, 3, (3, rows, 4))
    for (mean, var), (ref_mean, ref_var) in zip(GPStack(gps).mean_and_variance(z, noise=False),
                                                ref_stack_mean_and_variance(refs, z)):
        assert_close(mean, ref_mean)
        assert_close(var, ref_var)
    assert_close(GPStack(gps).means(z), ref_stack_means(refs, z))


@pytest.mark.parametrize("mean", [ZeroMean(), LinearMean()], ids=["zero", "linear"])
def test_the_closed_form_gradient_is_todays(mean):
    rng = np.random.default_rng(4)
    V, b, d = 3, 24, 4
    params = {k: torch.tensor(np.stack([random_params(d, isinstance(mean, LinearMean), rng)[k] for _ in range(V)]))
              for k in random_params(d, isinstance(mean, LinearMean), rng)}
    z, t = torch.tensor(rng.normal(size=(V, b, d))), torch.tensor(rng.normal(size=(V, b)))
    loss, grads = Workspace(V, b, d, mean, RBF()).loss_and_grad(params, z, t)
    ref_loss, ref_grads = ref_closed_form(params, z, t)
    assert_close(loss.numpy(), ref_loss)
    assert set(grads) == set(ref_grads)
    for k in grads:
        assert_close(grads[k].numpy(), ref_grads[k], err_msg=k)


@pytest.mark.parametrize("mean", ["zero", "linear"])
def test_the_design_rows_are_todays(mean):
    rng = np.random.default_rng(5)
    model = GPDriverModel(GPSpec(FS.dim, mean, 64), FS, random_params(FS.dim, mean == "linear", rng))
    model.condition(rng.normal(size=(80, FS.dim)), rng.normal(size=80))
    design = _GPDesign.of(model)
    for got, want in zip((design.exponents, design.mean, design.alpha),
                         ref_design(FS, RefPredictor(model.get_shared(), model.cond_z, model.cond_t))):
        assert_close(got, want)


def test_a_model_of_objects_writes_the_file_of_a_model_of_names(tmp_path):
    """The mean and kernel given as objects or named by the spec: the same model, the same file bytes."""
    rng = np.random.default_rng(6)
    law_fs = make_feature_spec("dynamic", LAW_INPUTS)
    params, z, t = random_params(law_fs.dim, True, rng), rng.normal(size=(50, law_fs.dim)), rng.normal(size=50)
    named = [GPDriverModel(GPSpec(law_fs.dim, "linear", 32), law_fs, params),
             GPDriverModel(GPSpec(law_fs.dim, "zero", 32), law_fs, {k: v for k, v in params.items() if k != "mean_weights"},
                           law_prior=LawMean(law_fs, PASSIVE, DT), residual_scale=0.5, residual_variance="epistemic")]
    objects = [GPDriverModel(GPSpec(law_fs.dim, cond_cap=32), law_fs, params, mean=LinearMean(), kernel=RBF()),
               GPDriverModel(GPSpec(law_fs.dim, cond_cap=32), law_fs, named[1].get_shared(), mean=ZeroMean(),
                             law_prior=LawMean(law_fs, PASSIVE, DT), residual_scale=0.5, residual_variance="epistemic")]
    for a, b in zip(named, objects):
        a.condition(z, t)
        b.condition(z, t)
        files = []
        for model in (a, b):
            buffer = io.BytesIO()
            torch.save(model.to_payload(), buffer)
            files.append(buffer.getvalue())
        assert files[0] == files[1]
        save_model(b, tmp_path / f"{b.kind}.pt", {"vehicle": "v"})
        back = load_model(tmp_path / f"{b.kind}.pt")
        assert (back.kind, back.law, type(back.mean), back.residual_scale) == (a.kind, a.law, type(a.mean), a.residual_scale)
        assert_close(back.predict_dist(z[:9])[1], a.predict_dist(z[:9])[1])
    assert list(objects[1].to_payload()) == ["kind", "spec", "features", "state_dict", "law", "step_length",
                                             "residual_scale", "residual_variance"]


# -- a user's kernel: a Matérn 5/2, one class with no closed form, no stack and no design expansion ------
@dataclass(frozen=True)
class Matern52(Kernel):
    """c(z, z') = σ² (1 + √5 ρ + 5ρ²/3) exp(−√5 ρ), ρ = ‖(z − z')/l‖ (ARD)."""

    def initial_params(self, input_dim):
        return {"log_sigma_o": np.zeros(1), "log_lengthscale": np.zeros(input_dim)}

    def param_bounds(self, input_dim):
        return {"log_sigma_o": (-12.0, 12.0), "log_lengthscale": (-12.0, 12.0)}

    def train_box(self, input_dim):
        return {"log_sigma_o": (-7.0, 7.0), "log_lengthscale": (-7.0, 7.0)}

    def matrix(self, params, z1, z2):
        a, b = z1 / torch.exp(params["log_lengthscale"]), z2 / torch.exp(params["log_lengthscale"])
        sq = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * a @ b.T
        rho = math.sqrt(5.0) * torch.sqrt(sq.clamp_min(1e-30))  # the floor: a finite gradient at ρ = 0
        return torch.exp(2.0 * params["log_sigma_o"]) * (1.0 + rho + rho * rho / 3.0) * torch.exp(-rho)


def oscillation() -> np.ndarray:
    t = np.arange(0.0, 30.0, DT)
    return np.interp(t, [0, 5, 10, 15, 20, 30], [15, 15, 10, 10, 15, 15])


@pytest.fixture(scope="module")
def passive_run():
    """A real SUMO run of the passive class behind the oscillation, and its standardised training pairs."""
    traj = simulate(oscillation(), [Follower("v", LinearACC(PASSIVE))], step_length=DT)
    columns = SimpleNamespace(gap=traj.gap[:, 0], speed=traj.speed[:, 0], leader_speed=traj.leader_speed,
                              accel=traj.accel[:, 0], leader_accel=traj.leader_accel)
    x, y = training_pairs(FS, columns, DT)
    return traj, columns, FS.standardize_x(x), FS.standardize_y(y)


def trained(template, z, t, rounds: int = 3):
    settings = ClientSettings(local_steps=25, sgd=SGDSettings(lr=0.05, batch_size=128), seed=3)
    return VehicleClient("v", template, z, t, settings).train_local(rounds)


def drives_like_the_truth(model, traj) -> float:
    """Speed RMSE (m/s) of the model driving in SUMO behind the leader of ``traj`` against ``traj``'s follower."""
    replay = simulate(oscillation(), [Follower("v", LearnedController(model), initial_gap=float(traj.gap[0, 0]))],
                      step_length=DT, on_collision="record")
    assert not replay.collisions
    return float(np.sqrt(np.mean((replay.speed[:, 0] - traj.speed[:, 0]) ** 2)))


def test_a_user_kernel_trains_predicts_and_drives(passive_run):
    traj, _, z, t = passive_run
    template = GPDriverModel(GPSpec(FS.dim, "linear", 256), FS, kernel=Matern52())
    assert not batchable(template)  # no closed form: the fleet trainer falls back to autograd
    assert set(template.get_shared()) == {"log_sigma_o", "log_lengthscale", "log_sigma_eps", "mean_weights"}
    settings = SGDSettings(lr=0.05, batch_size=64)
    fleet, alone = [copy.deepcopy(template) for _ in range(2)], [copy.deepcopy(template) for _ in range(2)]
    got = sgd_steps_batched(fleet, [z, z[::2]], [t, t[::2]], 6, settings, [1, 2])
    for i, (model, ref) in enumerate(zip(fleet, alone)):
        assert_close(got[i], sgd_steps(ref, (z, z[::2])[i], (t, t[::2])[i], 6, settings, i + 1))
        for k, v in ref.get_shared().items():
            assert_close(model.get_shared()[k], v, err_msg=k)
    model = trained(template, z, t)
    assert model.get_shared()["log_sigma_eps"][0] < np.log(0.1) - 1.0  # it learned (θ₀: σ_ε = 0.1)
    # the posterior through the generic cross kernel, against the explicit formulas
    params = {k: torch.tensor(v) for k, v in model.get_shared().items()}
    Z, x = torch.tensor(model.cond_z), traj_inputs(traj)[::37]
    zs = torch.tensor(FS.standardize_x(x))
    with torch.no_grad():
        K = Matern52().matrix(params, Z, Z) + (math.exp(2 * params["log_sigma_eps"][0]) + JITTER) * torch.eye(len(Z), dtype=DTYPE)
        m_z, m_s = LinearMean().torch(Z, params), LinearMean().torch(zs, params)
        ks = Matern52().matrix(params, zs, Z)
        mean = m_s + ks @ torch.linalg.solve(K, torch.tensor(model.cond_t) - m_z)
        var = math.exp(2 * params["log_sigma_o"][0]) - (ks * torch.linalg.solve(K, ks.T).T).sum(1)
    got_mean, got_var = model.predict_dist(x, noise=False)
    assert_close(got_mean, FS.unstandardize_y(mean.numpy()), rtol=1e-9, atol=1e-9)
    assert_close(got_var, var.numpy() * FS.target_scale ** 2, rtol=1e-7, atol=1e-9)
    assert_close(model.predict(x), got_mean)
    # it drives in SUMO through the model's own predict (no design expansion), close to the class it learned
    assert LearnedController(model)._gp is None
    assert drives_like_the_truth(model, traj) < 0.01
    with pytest.raises(ValueError, match="RBF kernel, not LinearMean and Matern52"):
        model.to_payload()


def traj_inputs(traj) -> np.ndarray:
    """The raw model inputs of every row of a one-follower run."""
    return np.column_stack([traj.gap[:, 0], traj.leader_speed - traj.speed[:, 0], traj.speed[:, 0], traj.leader_accel])


def test_a_user_kernel_rolls_out_sampled_beside_an_rbf_gp(passive_run):
    """Matérn and RBF GPs stepped together (their GPs cannot stack: one at a time) give each one's own bands."""
    traj, columns, z, t = passive_run
    matern = GPDriverModel(GPSpec(FS.dim, "zero", 64), FS, kernel=Matern52())
    rbf = GPDriverModel(GPSpec(FS.dim, "zero", 64), FS)
    for model in (matern, rbf):
        model.condition(z, t)
    track = SimpleNamespace(setting=None, **{k: np.asarray(v)[:120] for k, v in vars(columns).items()})
    together = lockstep_track_rollouts([matern, rbf], [track], DT, 6, [1, 2], [0.0, 0.5])
    for i, model in enumerate((matern, rbf)):
        alone = sampled_track_rollouts(model, [track], DT, 6, seed=i + 1, rho=(0.0, 0.5)[i])
        assert_close(together[i][0].speeds, alone[0].speeds)
    assert GPStack([matern.predictor(), rbf.predictor()]).cross is None  # two kinds of kernel: no stack
    assert GPStack([matern.predictor(), matern.predictor()]).cross is None  # a kernel without stack()


# -- a user's mean: a constant-time-headway law under the GP, and a trained constant ------------------
class ConstantTimeHeadway(FixedMean):
    """a = k_s·(gap − s₀ − h·v) + k_v·Δv (m/s²), a fixed law the GP's residual is added to."""

    def __init__(self, features, k_s: float = 0.1, k_v: float = 0.5, s0: float = 7.0, h: float = 1.5):
        self.features, self.k_s, self.k_v, self.s0, self.h = features, k_s, k_v, s0, h
        self.cols = [features.inputs.index(name) for name in ("gap", "dv", "speed")]

    def _law(self, x):
        gap, dv, v = (x[:, j] for j in self.cols)
        a = self.k_s * (gap - self.s0 - self.h * v) + self.k_v * dv
        return (a - self.features.target_center) / self.features.target_scale

    def __call__(self, z):
        z = np.atleast_2d(z)
        return self._law(np.asarray(self.features.centers) + np.asarray(self.features.scales) * z)

    def torch(self, z):
        return self._law(torch.as_tensor(self.features.centers) + torch.as_tensor(self.features.scales) * z)


def test_a_user_law_mean_trains_predicts_and_drives(passive_run):
    traj, _, z, t = passive_run
    law = ConstantTimeHeadway(FS)
    template = GPDriverModel(GPSpec(FS.dim, "zero", 256), FS, law_prior=law)
    assert template.kind == "gp_physics" and template.law is None
    assert batchable(template)  # the GP's own mean and kernel have closed forms: only its targets are t − m(z)
    settings = SGDSettings(lr=0.05, batch_size=64)
    fleet, alone = copy.deepcopy(template), copy.deepcopy(template)
    assert_close(sgd_steps_batched([fleet], [z], [t], 6, settings, [4])[0], sgd_steps(alone, z, t, 6, settings, 4),
                 rtol=1e-10)
    for k, v in alone.get_shared().items():
        assert_close(fleet.get_shared()[k], v, rtol=1e-10, err_msg=k)
    model = trained(template, z, t)
    assert_close(model.cond_t, (t - law(z))[conditioning_indices(len(t), 256)])  # conditioned on the residual
    x = traj_inputs(traj)[::29]
    zs = FS.standardize_x(x)
    r = model.predictor()(zs)  # the GP's posterior mean of the residual
    assert_close(model.predict(x), FS.unstandardize_y(law(zs) + r))
    scaled = copy.deepcopy(model)
    scaled.residual_scale = 0.5
    assert_close(scaled.predict(x), FS.unstandardize_y(law(zs) + 0.5 * r))
    scaled.residual_scale = 0.0
    mean, var = scaled.predict_dist(x)  # c_r = 0, "scaled": the law alone and its training residual
    assert_close(mean, FS.unstandardize_y(law(zs)))
    assert_close(var, np.full(len(x), max(model.predictor().noise_var, np.mean(model.cond_t ** 2)) * FS.target_scale ** 2))
    assert LearnedController(model)._gp is None  # t̂ = m + c_r·r̄: the model's own predict
    assert drives_like_the_truth(model, traj) < 0.01  # the GP's residual makes the law drive like the car
    assert drives_like_the_truth(scaled, traj) > 0.3  # the law alone (c_r = 0) does not
    with pytest.raises(ValueError, match="not a ConstantTimeHeadway"):
        model.to_payload()
    with pytest.raises(ValueError, match="with_law needs a model with a law prior mean"):
        model.with_law(PASSIVE)


@dataclass(frozen=True)
class ConstantMean(Mean):
    """m_r = c, a constant shared by the federation (``mean_constant``)."""

    name = "constant"

    def initial_params(self, input_dim):
        return {"mean_constant": np.zeros(1)}

    def param_bounds(self, input_dim):
        return {"mean_constant": (-1e3, 1e3)}

    def train_box(self, input_dim):
        return {"mean_constant": (-100.0, 100.0)}

    def __call__(self, z, params):
        return np.full(z.shape[0], params["mean_constant"][0])

    def torch(self, z, params):
        return params["mean_constant"][0] * torch.ones(z.shape[0], dtype=z.dtype)


def test_a_user_trained_mean_federates_and_predicts(passive_run):
    traj, _, z, t = passive_run
    template = GPDriverModel(GPSpec(FS.dim, cond_cap=128), FS, mean=ConstantMean())
    assert template.spec.mean == "constant" and not batchable(template)  # autograd for its constant
    settings = ClientSettings(local_steps=10, sgd=SGDSettings(lr=0.05, batch_size=64), seed=3)
    clients = [VehicleClient(name, template, z[part], t[part] + shift, settings)
               for name, part, shift in (("a", slice(0, None, 2), 0.3), ("b", slice(1, None, 2), 0.3))]
    fed = run_inprocess(clients, template.get_shared(), FedAvg(template.get_shared(), template.param_bounds()), 3,
                        progress=False)
    constant = fed.params["mean_constant"][0]
    assert 0.0 < constant < 0.6  # moved from 0 toward the shift both cars' data carry
    model = copy.deepcopy(template)
    model.set_shared(fed.params)
    model.condition(z, t + 0.3)
    x = traj_inputs(traj)[::31]
    zs = FS.standardize_x(x)
    p = model.predictor()
    assert_close(p.mean(zs), np.full(len(zs), constant))
    assert_close(model.predict(x), FS.unstandardize_y(constant + p.cross.numpy(zs) @ p.alpha))
    assert _GPDesign.of(model) is None  # not affine as far as the adapter knows: the model's own predict
    state = SimpleNamespace(gap=x[:, 0], speed=x[:, 2], leader_speed=x[:, 2] + x[:, 1], leader_accel=x[:, 3],
                            accel=np.zeros(len(x)))
    assert_close(LearnedController(model).predict(state, DT), model.predict(x))
    with pytest.raises(ValueError, match="not ConstantMean and RBF"):
        model.to_payload()
