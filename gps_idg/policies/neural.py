"""The global policy of GPS: a Gaussian MLP trained by precision-weighted regression (the S-step).

pi(u | x) = N(mean_theta(x), diag(var)), with mean_theta an MLP (ReLU hidden layers, linear
output) on the normalised state (x - obs_mean) / obs_std.

S-step (GPS's ``policy_opt`` update). Given, for every sample n and step t of every condition,
the state x_nt, the local controller's mean action  u_nt = K_t x_nt + k_t  and its precision
P_nt = inv(pol_covar_t), and optional weights w_nt:

- weights are renormalised as GPS does: w <- w * (count / sum w), clipped at twice the median m
  of the weights above 1e-2, then divided by m (all ones stay all ones);
- the loss of a minibatch B is
  (1 / (2 |B|)) sum_{b in B} (u_b - mean(x_b))' w_b P_b (u_b - mean(x_b)),
  plus weight decay (Adam's L2 term, = GPS's 0.005 * sum ||theta||^2 / 2 on all parameters);
- Adam (torch.optim.Adam's update), fixed learning rate, minibatches drawn from permutations of
  the data made by a torch.Generator seeded from the given seed; a fresh optimiser per S-step
  (GPS kept Adam's moments across S-steps; a fresh one keeps the checkpoint to the network's
  state_dict). Two backends run the loop (``SStepConfig.backend``): ``"compiled"`` (default)
  runs all steps in one numba kernel (``gps_idg.maths.kernels.mlp``, BLAS for the products),
  about 7x faster at the peg's size; ``"torch"`` steps PyTorch operators: gradients written out
  by hand for this plain ReLU MLP (``minibatch_loss_and_grad``, checked against autograd in the
  tests, 2.5x faster than autograd) and ``FusedAdam`` (torch's fused CPU Adam kernel without
  the Optimizer wrapper, bit-identical to ``torch.optim.Adam(fused=True)``). The two agree to
  float32 rounding step by step (tests/test_neural.py);
- observation normalisation: mean and std (floored at 1e-3) of the first S-step's states, kept
  afterwards as buffers (part of ``state_dict``);
- the variance in closed form, diagonal:  var = 1 / diag( (sum_nt P_nt + 2 count ent_reg I)
  / sum_nt w_nt ), i.e. 1 / mean diag(P) for unit weights and no entropy regulariser.

Shapes: states [..., dX], actions [..., dU], precisions [..., dU, dU]; any leading axes (e.g.
[M, N, T]) are flattened for training. ``act`` and ``prob`` take and return float64 numpy.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from gps_idg.policies.neural_config import PolicyNetConfig, SStepConfig

__all__ = [
    "SStepResult",
    "GaussianMLPPolicy",
    "normalise_weights",
    "minibatch_loss_and_grad",
    "FusedAdam",
]


@dataclass(frozen=True, eq=False)
class SStepResult:
    """Diagnostics of one S-step."""

    losses: np.ndarray
    """[iterations // loss_every] mean minibatch loss (without weight decay) per window."""
    final_loss: float
    """Weighted loss over all training data after training (without weight decay)."""
    var: np.ndarray
    """[dU] the new diagonal policy variance."""
    seconds: float
    """Wall time of the training loop."""


@contextlib.contextmanager
def _torch_threads(n: int):
    """Run with n torch intra-op threads (n = 0: unchanged), then restore the setting."""
    old = torch.get_num_threads()
    if n > 0 and n != old:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != old:
            torch.set_num_threads(old)


class FusedAdam:
    """Adam exactly as ``torch.optim.Adam(params, lr, weight_decay=wd, fused=True)`` steps it on
    the CPU (the same ATen kernel, ``torch._fused_adam_``, on the same state: first and second
    moments, a float32 step count per tensor), without the ``torch.optim.Optimizer`` machinery.

    At this network's size one S-step is thousands of microsecond-sized updates, and the
    Optimizer's per-call work (hooks, grouping the tensors by device and dtype, the profiler
    context) cost as much as the update itself; its constructor also imports ``torch._dynamo``
    (about 2 s, once per process). The steps are bit-identical to ``torch.optim.Adam``'s
    (tests/test_neural.py checks every parameter after hundreds of steps).

    The gradients are read from each parameter's ``.grad`` (allocated before construction and
    written in place, as ``minibatch_loss_and_grad`` does).
    """

    def __init__(self, params: list, lr: float, weight_decay: float = 0.0,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        if any(p.grad is None for p in params):
            raise ValueError("FusedAdam needs every parameter's .grad allocated")
        if len({(p.device, p.dtype) for p in params}) != 1:
            raise ValueError("FusedAdam needs all parameters on one device with one dtype")
        self.params = list(params)
        self.grads = [p.grad for p in self.params]
        self.exp_avgs = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]
        self.lr, self.weight_decay = float(lr), float(weight_decay)
        self.beta1, self.beta2 = float(betas[0]), float(betas[1])
        self.eps = float(eps)

    @torch.no_grad()
    def step(self) -> None:
        torch._foreach_add_(self.steps, 1)
        torch._fused_adam_(
            self.params, self.grads, self.exp_avgs, self.exp_avg_sqs, [], self.steps,
            amsgrad=False, lr=self.lr, beta1=self.beta1, beta2=self.beta2,
            weight_decay=self.weight_decay, eps=self.eps, maximize=False, grad_scale=None, found_inf=None,
        )


def normalise_weights(wt: np.ndarray) -> np.ndarray:
    """GPS's sample-weight renormalisation: mean one, clipped at twice the robust median, / median.

    Args:
        wt: non-negative weights [...] with at least one above 1e-2 after rescaling.

    Returns:
        weights of the same shape.
    """
    wt = np.asarray(wt, dtype=np.float64)
    wt = wt * (wt.size / np.sum(wt))
    med = np.median(wt[wt > 1e-2])
    return np.minimum(wt, 2.0 * med) / med


def minibatch_loss_and_grad(
    linears: list[nn.Linear], x: torch.Tensor, u: torch.Tensor, P: torch.Tensor
) -> torch.Tensor:
    """Loss (1 / (2 B)) sum_b r_b' P_b r_b with r = u - mlp(x); its gradients go into ``.grad``.

    Args:
        linears: the MLP's layers (ReLU between consecutive ones, none after the last), each
            with ``.grad`` tensors allocated for weight and bias.
        x: normalised states [B, dX]; u: targets [B, dU]; P: symmetric weights [B, dU, dU].

    Returns:
        the loss (0-d tensor). Call under ``torch.no_grad()``.
    """
    acts, pre = [x], []
    h = x
    last = len(linears) - 1
    for i, layer in enumerate(linears):
        z = torch.addmm(layer.bias, h, layer.weight.t())
        if i < last:
            pre.append(z)
            h = torch.relu(z)
            acts.append(h)
        else:
            h = z
    r = u - h
    Pr = torch.bmm(P, r.unsqueeze(2)).squeeze(2)
    scale = 1.0 / (2.0 * x.shape[0])
    loss = (r * Pr).sum() * scale
    d = Pr.mul_(-2.0 * scale)  # d loss / d output (P symmetric)
    for i in range(last, -1, -1):
        layer = linears[i]
        torch.mm(d.t(), acts[i], out=layer.weight.grad)
        torch.sum(d, 0, out=layer.bias.grad)
        if i > 0:
            d = torch.mm(d, layer.weight).mul_(pre[i - 1] > 0)
    return loss


class GaussianMLPPolicy(nn.Module):
    """Gaussian MLP policy with observation normalisation and a diagonal closed-form variance.

    Args:
        dX: state size.
        dU: action size.
        config: architecture and initial variance.
        seed: seed of the torch.Generator that draws the initial weights (torch's default
            Linear initialisation: Kaiming-uniform weights, uniform biases).
    """

    def __init__(self, dX: int, dU: int, config: PolicyNetConfig = PolicyNetConfig(), seed: int = 0):
        super().__init__()
        self.dX, self.dU, self.config = int(dX), int(dU), config
        sizes = (self.dX, *config.hidden, self.dU)
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(nn.Linear(a, b))
            if i < len(sizes) - 2:
                layers.append(nn.ReLU())
        self.net = nn.Sequential(*layers)
        gen = torch.Generator().manual_seed(int(seed))
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                # torch's default Linear initialisation, drawn from our generator
                nn.init.kaiming_uniform_(layer.weight, a=5**0.5, generator=gen)
                bound = 1.0 / layer.in_features**0.5
                nn.init.uniform_(layer.bias, -bound, bound, generator=gen)
        self.register_buffer("obs_mean", torch.zeros(self.dX))
        self.register_buffer("obs_std", torch.ones(self.dX))
        self.register_buffer("normaliser_set", torch.tensor(False))
        init_var = torch.full((self.dU,), float(config.init_var), dtype=torch.float64)
        self.register_buffer("var", init_var)

    def _linears(self) -> list[nn.Linear]:
        return [m for m in self.net if isinstance(m, nn.Linear)]

    # ------------------------------------------------------------------ evaluation
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Mean action [..., dU] of raw (unnormalised) states x [..., dX] (float32)."""
        return self.net((x - self.obs_mean) / self.obs_std)

    def _mean_numpy(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        if x.shape[-1] != self.dX:
            raise ValueError(f"states must be [..., {self.dX}], got {x.shape}")
        with torch.inference_mode(), _torch_threads(self.config.num_threads):
            xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
            return self.forward(xt).numpy().astype(np.float64)

    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Batched actions mean(x) + sqrt(var) * noise (the sampler's controller interface).

        Args:
            t: time index (unused: the policy is stationary; kept for the sampler's interface).
            x: states [..., dX].
            noise: standard-normal draws [..., dU], or None for the mean.

        Returns:
            u [..., dU] float64.
        """
        u = self._mean_numpy(x)
        if noise is not None:
            u = u + np.sqrt(self.var.numpy()) * noise
        return u

    def prob(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean [..., dU] and covariance [..., dU, dU] of pi(u | x) at states X [..., dX]."""
        mean = self._mean_numpy(X)
        covar = np.broadcast_to(np.diag(self.var.numpy()), mean.shape + (self.dU,)).copy()
        return mean, covar

    def jacobian(self, X: np.ndarray) -> np.ndarray:
        """d mean / d x [..., dU, dX] at raw states X [..., dX] (exact for the ReLU MLP, float64).

        Chains the layers' weights through the ReLU masks and the input normalisation:
        J = W_L D_{L-1} W_{L-1} ... D_1 W_1 diag(1 / obs_std).
        """
        X = np.asarray(X, dtype=np.float64)
        lead = X.shape[:-1]
        h = (X.reshape(-1, self.dX) - self.obs_mean.double().numpy()) / self.obs_std.double().numpy()
        J = np.broadcast_to(np.diag(1.0 / self.obs_std.double().numpy()), (h.shape[0], self.dX, self.dX))
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                W = layer.weight.detach().double().numpy()
                h = h @ W.T + layer.bias.detach().double().numpy()
                J = W @ J
            elif isinstance(layer, nn.ReLU):
                mask = h > 0
                h = h * mask
                J = J * mask[:, :, None]
            else:
                raise TypeError(f"jacobian supports Linear and ReLU layers, not {type(layer).__name__}")
        return J.reshape(lead + (self.dU, self.dX))

    # ------------------------------------------------------------------ S-step
    def fit(
        self,
        X: np.ndarray,
        tgt_mean: np.ndarray,
        tgt_prc: np.ndarray,
        tgt_wt: np.ndarray | None = None,
        seed: int = 0,
        config: SStepConfig = SStepConfig(),
    ) -> SStepResult:
        """One S-step: precision-weighted regression of mean(x) onto the local controllers'
        actions.

        Args:
            X: states [..., dX] (e.g. [M, N, T, dX]).
            tgt_mean: local controllers' mean actions K_t x + k_t at those states [..., dU].
            tgt_prc: their precisions inv(pol_covar_t) [..., dU, dU].
            tgt_wt: weights [...] (None: all ones, as in MDGPS).
            seed: seed of the torch.Generator for the minibatch order.
            config: training settings.

        Returns:
            SStepResult; the policy's weights, normaliser (first call only) and var are updated.
        """
        dX, dU = self.dX, self.dU
        X = np.asarray(X, dtype=np.float64).reshape(-1, dX)
        n = X.shape[0]
        target = np.asarray(tgt_mean, dtype=np.float64).reshape(n, dU)
        prc = np.asarray(tgt_prc, dtype=np.float64).reshape(n, dU, dU)
        wt = np.ones(n) if tgt_wt is None else normalise_weights(np.asarray(tgt_wt).reshape(n))
        if n < 1:
            raise ValueError("fit needs at least one sample")

        if not bool(self.normaliser_set):
            self.obs_mean.copy_(torch.from_numpy(X.mean(axis=0)).float())
            self.obs_std.copy_(torch.from_numpy(np.maximum(X.std(axis=0), 1e-3)).float())
            self.normaliser_set.fill_(True)
        losses, final, seconds = self._train(*self._training_tensors(X, target, prc, wt), seed, config)

        A = (prc.sum(axis=0) + 2.0 * n * config.ent_reg * np.ones((dU, dU))) / wt.sum()
        var = 1.0 / np.diag(A)
        self.var.copy_(torch.from_numpy(var))
        return SStepResult(
            losses=losses.numpy().astype(np.float64), final_loss=final, var=var, seconds=seconds
        )

    def _training_tensors(self, X: np.ndarray, target: np.ndarray, prc: np.ndarray, wt: np.ndarray
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the training loop touches, precomputed in float32: the normalised states [n, dX],
        the targets [n, dU] and the weighted, symmetrised precisions [n, dU, dU]."""
        Xt = ((torch.from_numpy(X).float() - self.obs_mean) / self.obs_std).contiguous()
        Ut = torch.from_numpy(target).float()
        Pw = wt[:, None, None] * prc
        Pt = torch.from_numpy(0.5 * (Pw + np.swapaxes(Pw, -1, -2))).float()
        return Xt, Ut, Pt

    def _train(self, Xt: torch.Tensor, Ut: torch.Tensor, Pt: torch.Tensor, seed: int, config: SStepConfig
               ) -> tuple[torch.Tensor, float, float]:
        """`config.iterations` Adam steps on minibatches of the training tensors; returns the
        mean loss per `loss_every` window, the final weighted loss over all data and the wall
        time of the loop.

        The minibatch order (permutations of the data from a torch.Generator seeded by `seed`)
        is drawn up front, the same for both backends (``_loop_compiled``, ``_loop_torch``).
        """
        n = Xt.shape[0]
        bs = int(config.batch_size)
        iters = int(config.iterations)
        gen = torch.Generator().manual_seed(int(seed))
        n_perm = -(-iters * bs // n)  # ceil
        order = torch.cat([torch.randperm(n, generator=gen) for _ in range(n_perm)])[: iters * bs]
        order = order.view(iters, bs)

        linears = self._linears()
        window = max(1, int(config.loss_every))
        start = time.perf_counter()
        loop = self._loop_compiled if config.backend == "compiled" else self._loop_torch
        losses = loop(linears, Xt, Ut, Pt, order, window, config)
        with _torch_threads(config.num_threads), torch.no_grad():
            r = Ut - self.net(Xt)
            final = float((r.unsqueeze(1) @ Pt @ r.unsqueeze(2)).sum() / (2.0 * n))
        return losses, final, time.perf_counter() - start

    def _loop_torch(self, linears: list[nn.Linear], Xt: torch.Tensor, Ut: torch.Tensor, Pt: torch.Tensor,
                    order: torch.Tensor, window: int, config: SStepConfig) -> torch.Tensor:
        """The training loop on PyTorch operators (``backend = "torch"``): the hand-written
        gradients and ``FusedAdam``, the minibatches gathered in chunks of 500 steps; returns
        the mean loss of every window."""
        iters = order.shape[0]
        params = [p for layer in linears for p in (layer.weight, layer.bias)]
        for p in params:
            p.grad = torch.zeros_like(p)
        opt = FusedAdam(params, lr=config.lr, weight_decay=config.weight_decay)
        losses = torch.zeros(iters // window)
        acc = torch.zeros(())
        chunk = 500
        with _torch_threads(config.num_threads), torch.no_grad():
            for c0 in range(0, iters, chunk):
                idx = order[c0 : c0 + chunk]
                Xb, Ub, Pb = Xt[idx], Ut[idx], Pt[idx]
                for j in range(idx.shape[0]):
                    acc += minibatch_loss_and_grad(linears, Xb[j], Ub[j], Pb[j])
                    opt.step()
                    i = c0 + j + 1
                    if i % window == 0:
                        losses[i // window - 1] = acc / window
                        acc.zero_()
        for p in params:
            p.grad = None
        return losses

    def _loop_compiled(self, linears: list[nn.Linear], Xt: torch.Tensor, Ut: torch.Tensor,
                       Pt: torch.Tensor, order: torch.Tensor, window: int, config: SStepConfig
                       ) -> torch.Tensor:
        """The training loop in one call of the compiled kernel (``maths.kernels.mlp``): the
        parameters go in as one flat float32 vector and come back into the layers; returns the
        mean loss of every window."""
        from threadpoolctl import threadpool_limits

        from gps_idg.maths.kernels import mlp

        sizes = (linears[0].in_features, *(layer.out_features for layer in linears))
        w_off, b_off, _ = mlp.flat_layout(sizes)
        theta = np.concatenate([np.concatenate([layer.weight.detach().numpy().ravel(),
                                                layer.bias.detach().numpy()]) for layer in linears])
        theta = np.ascontiguousarray(theta, dtype=np.float32)
        exp_avg, exp_avg_sq = np.zeros_like(theta), np.zeros_like(theta)
        losses = np.zeros(order.shape[0] // window, dtype=np.float32)
        limits = threadpool_limits(limits=config.num_threads, user_api="blas") if config.num_threads > 0 \
            else contextlib.nullcontext()
        with limits:
            mlp.adam_regression(theta, np.array(sizes, dtype=np.int64), w_off, b_off, Xt.numpy(), Ut.numpy(),
                                np.ascontiguousarray(Pt.numpy()),
                                order.numpy().astype(np.int64), float(config.lr), float(config.weight_decay),
                                0.9, 0.999, 1e-8, exp_avg, exp_avg_sq, losses, int(window))
        with torch.no_grad():
            for layer, wo, bo in zip(linears, w_off, b_off):
                n_w = layer.weight.numel()
                layer.weight.copy_(torch.from_numpy(theta[wo: wo + n_w].reshape(layer.weight.shape)))
                layer.bias.copy_(torch.from_numpy(theta[bo: bo + layer.bias.numel()]))
        return torch.from_numpy(losses)
