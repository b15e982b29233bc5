"""Compiled S-step: Adam on a ReLU MLP's precision-weighted regression loss (numba, float32).

One call runs a whole S-step's training loop, every minibatch step in compiled code:

    for each step i (rows order[i] of the data):
        r_b  = U_b - mlp(X_b)                       (ReLU hidden layers, linear output)
        loss = (1 / (2 B)) sum_b r_b' P_b r_b       (P_b symmetric)
        g    = d loss / d theta                     (backpropagation, written out)
        Adam step on theta with L2 weight decay, as torch.optim.Adam does it:
            g <- g + wd theta;  m <- m + (1 - b1) (g - m);  v <- b2 v + (1 - b2) g^2
            theta <- theta - (lr / (1 - b1^i)) m / (sqrt(v) / sqrt(1 - b2^i) + eps)

The parameters are one flat float32 vector: for each layer, its weight [out, in] row-major, then
its bias [out] (the layout ``flat_layout`` describes). The matrix products go to BLAS (sgemm);
everything else is loops. Why compiled: the network is tiny (minibatches of 25 through a 42 x
42 network), so an S-step of 4000 steps spent most of its time in PyTorch's per-operator
dispatch (about 15 operators a step at 10-15 us each), not in arithmetic.

The result agrees with the PyTorch path (``minibatch_loss_and_grad`` with ``FusedAdam``) to
float32 rounding, step by step; over thousands of steps the two drift apart at the rounding
level, as any two float32 summation orders do. ``tests/test_neural.py`` compares them.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["flat_layout", "adam_regression"]


def flat_layout(sizes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, int]:
    """Offsets of each layer's weight and bias in the flat parameter vector.

    Args:
        sizes: layer widths (d_in, hidden..., d_out).

    Returns:
        (w_off [L], b_off [L], total size), int64.
    """
    w_off, b_off, pos = [], [], 0
    for din, dout in zip(sizes[:-1], sizes[1:]):
        w_off.append(pos)
        pos += din * dout
        b_off.append(pos)
        pos += dout
    return np.array(w_off, dtype=np.int64), np.array(b_off, dtype=np.int64), pos


@numba.njit(cache=True, nogil=True)
def _forward(theta, sizes, w_off, b_off, x, acts, a_off):
    """Forward pass of the minibatch x [B, d0]; activations into acts; returns the output."""
    L = sizes.shape[0] - 1
    B = x.shape[0]
    h = acts[a_off[0]: a_off[0] + B * sizes[0]].reshape(B, sizes[0])
    h[:, :] = x
    for layer in range(L):
        din, dout = sizes[layer], sizes[layer + 1]
        W = theta[w_off[layer]: w_off[layer] + dout * din].reshape(dout, din)
        b = theta[b_off[layer]: b_off[layer] + dout]
        z = acts[a_off[layer + 1]: a_off[layer + 1] + B * dout].reshape(B, dout)
        z[:, :] = np.dot(h, W.T)
        hidden = layer < L - 1
        for i in range(B):
            for j in range(dout):
                val = z[i, j] + b[j]
                if hidden and val < 0:
                    val = np.float32(0.0)
                z[i, j] = val
        h = z
    return h


@numba.njit(cache=True, nogil=True)
def _activation_offsets(sizes, B):
    """Offset of each layer's activations [B, width] in the one activation buffer, and its size."""
    a_off = np.empty(sizes.shape[0], dtype=np.int64)
    tot = 0
    for layer in range(sizes.shape[0]):
        a_off[layer] = tot
        tot += B * sizes[layer]
    return a_off, tot


@numba.njit(cache=True, nogil=True)
def _output_grad(out, U, P, rows, d):
    """Loss sum_b r_b' P_b r_b / (2 B) of r = U[rows] - out; d = its gradient w.r.t. out."""
    B, dU = out.shape
    scale = 1.0 / (2.0 * B)
    loss = 0.0
    for i in range(B):
        row = rows[i]
        for j in range(dU):
            pr = 0.0
            for k in range(dU):
                pr += P[row, j, k] * (U[row, k] - out[i, k])
            loss += (U[row, j] - out[i, j]) * pr
            d[i, j] = -2.0 * scale * pr
    return loss * scale


@numba.njit(cache=True, nogil=True)
def _backprop(theta, sizes, w_off, b_off, acts, a_off, d, grad):
    """Gradients of every weight and bias into grad, from d = d loss / d output."""
    L = sizes.shape[0] - 1
    B = d.shape[0]
    dcur = d
    for layer in range(L - 1, -1, -1):
        din, dout = sizes[layer], sizes[layer + 1]
        h = acts[a_off[layer]: a_off[layer] + B * din].reshape(B, din)
        gW = grad[w_off[layer]: w_off[layer] + dout * din].reshape(dout, din)
        gW[:, :] = np.dot(dcur.T, h)
        gb = grad[b_off[layer]: b_off[layer] + dout]
        for j in range(dout):
            s = np.float32(0.0)
            for i in range(B):
                s += dcur[i, j]
            gb[j] = s
        if layer > 0:
            W = theta[w_off[layer]: w_off[layer] + dout * din].reshape(dout, din)
            dn = np.dot(dcur, W)
            for i in range(B):
                for j in range(din):
                    if h[i, j] <= 0:
                        dn[i, j] = 0
            dcur = dn


@numba.njit(cache=True, nogil=True)
def _adam_step(theta, grad, exp_avg, exp_avg_sq, t, lr, weight_decay, beta1, beta2, eps):
    """Step t (from 1) of torch.optim.Adam's update with L2 weight decay, in place."""
    bc1 = 1.0 - beta1 ** t
    bc2_sqrt = np.sqrt(1.0 - beta2 ** t)
    step_size = np.float32(lr / bc1)
    inv_bc2 = np.float32(1.0 / bc2_sqrt)
    b1c, b2, b2c = np.float32(1.0 - beta1), np.float32(beta2), np.float32(1.0 - beta2)
    wd, ep = np.float32(weight_decay), np.float32(eps)
    for p in range(theta.shape[0]):
        g = grad[p] + wd * theta[p]
        m = exp_avg[p] + b1c * (g - exp_avg[p])
        v = b2 * exp_avg_sq[p] + b2c * g * g
        exp_avg[p] = m
        exp_avg_sq[p] = v
        theta[p] -= step_size * m / (np.sqrt(v) * inv_bc2 + ep)


@numba.njit(cache=True, nogil=True)
def adam_regression(theta, sizes, w_off, b_off, X, U, P, order, lr, weight_decay, beta1, beta2, eps,
                    exp_avg, exp_avg_sq, losses, loss_every):
    """Run ``order.shape[0]`` Adam steps on minibatches ``order[i]`` of (X, U, P), in place.

    Args:
        theta: flat float32 parameters, updated in place.
        sizes: int64 layer widths (d_in, hidden..., d_out).
        w_off, b_off: int64 offsets of each layer's weight and bias in theta (``flat_layout``).
        X: [n, d_in] normalised states; U: [n, d_out] targets; P: [n, d_out, d_out] symmetric
            weights (float32, C-contiguous).
        order: int64 [steps, B] minibatch rows.
        lr, weight_decay, beta1, beta2, eps: Adam's settings.
        exp_avg, exp_avg_sq: float32 Adam moments like theta (zeros for a fresh optimiser),
            updated in place.
        losses: float32 [steps // loss_every]: the mean minibatch loss of every window.
        loss_every: window length.
    """
    steps, B = order.shape
    a_off, tot = _activation_offsets(sizes, B)
    acts = np.empty(tot, dtype=np.float32)
    grad = np.empty_like(theta)
    xb = np.empty((B, sizes[0]), dtype=np.float32)
    d = np.empty((B, sizes[sizes.shape[0] - 1]), dtype=np.float32)
    acc = 0.0
    for it in range(steps):
        for i in range(B):
            xb[i, :] = X[order[it, i]]
        out = _forward(theta, sizes, w_off, b_off, xb, acts, a_off)
        acc += _output_grad(out, U, P, order[it], d)
        _backprop(theta, sizes, w_off, b_off, acts, a_off, d, grad)
        _adam_step(theta, grad, exp_avg, exp_avg_sq, it + 1, lr, weight_decay, beta1, beta2, eps)
        if (it + 1) % loss_every == 0:
            losses[(it + 1) // loss_every - 1] = acc / loss_every
            acc = 0.0
