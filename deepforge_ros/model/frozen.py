"""The trained network for inference only: its weights as contiguous float32 numpy arrays.

``FrozenNetwork`` computes what ``DeepForgeNet.forward`` computes (the same layers and GRU
equations, float32 throughout) without torch's per-operator dispatch, which dominates a batch-1
call of a network this small: torch's GRU runs 32 steps of about ten tiny operators each, ~9 us
a step. Here the GRU's input projections for all 32 steps are one matrix product and each step
is one small matrix product plus seven numpy ufuncs writing into preallocated buffers (~4 us);
the matrix products go to the BLAS that numpy ships (OpenBLAS), which on this project's CPU
(AMD EPYC) is 1.1-1.8x faster than the MKL inside the torch wheel for these shapes, with the
weights stored (in, out) (for a few rows 2-3x faster than (out, in) with a transpose flag).
Results equal torch's up to float rounding (~1e-6 of the normalized range;
tests/test_model.py). Measured in benchmarks/bench_soft_sensor.py.

The network is split where its algebra allows (the MPC's grid search: many candidates share
their contours and only one output channel is wanted)::

    forward(c, s) = decode(encode(c) + strategy_part(s))

- ``encode``: conv + GRU + the contour columns of the first linear layer (with its bias), the
  part that depends on the contours only, computed once per distinct contour window;
- ``strategy_part``: the 9 strategy columns of the first linear layer, per sample;
- ``decode`` = ``output(hidden(.))``: ReLU and the hidden layers (``hidden``), then the output
  layer (``output``), optionally restricted to some outputs (``OutputSubset``: those columns of
  its weight only, so the others cost nothing); kept hidden activations give any sample's
  other outputs later for one more product.

Weights are copied at construction: later changes to the torch module are not seen. Threads:
numpy's BLAS picks its own thread count; ``BlasThreads`` sets it for the duration of a call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.special import expit
from threadpoolctl import ThreadpoolController
from torch import nn

from deepforge_ros import layout
from deepforge_ros.model.network import (
    N_CONTOURS,
    N_OUTPUTS,
    N_STRATEGY_COLS,
    N_STRATEGY_ROWS,
    SCALE_FLOOR,
    DeepForgeNet,
)

Float32Array = npt.NDArray[np.float32]
IndexArray = npt.NDArray[np.intp]
N_STRATEGY = N_STRATEGY_ROWS * N_STRATEGY_COLS


# Batches of 2..SMALL_BATCH rows multiply by 64-column slices of a weight (views, no copies).
# OpenBLAS packs the whole right-hand matrix for every product; for a few rows that packing
# costs more than the arithmetic, slices stay on its unpacked small-matrix path: 12 rows times
# the 512 x 1024 weight take 0.13 ms instead of 0.31 ms here. One row (gemv) and larger batches
# are fastest whole.
SMALL_BATCH = 12
SLICE_COLUMNS = 64


def product(x: Float32Array, weight: Float32Array) -> Float32Array:
    """``x @ weight`` for (M, K) x (K, N) float32, sliced over N for small M (SMALL_BATCH)."""
    m, n = len(x), weight.shape[1]
    if not 1 < m <= SMALL_BATCH or n <= SLICE_COLUMNS:
        return np.asarray(x @ weight)
    out = np.empty((m, n), dtype=np.float32)
    for start in range(0, n, SLICE_COLUMNS):
        stop = start + SLICE_COLUMNS
        np.matmul(x, weight[:, start:stop], out=out[:, start:stop])
    return out


def _f32(value: Any) -> Float32Array:
    """A torch tensor as a C-contiguous float32 numpy copy."""
    return np.array(value.detach().cpu().numpy(), dtype=np.float32, order="C")


@dataclass(frozen=True, eq=False)
class OutputSubset:
    """Some outputs of the network and the columns of the output layer that compute them.

    Attributes:
        indices: flat indices into the (6, 21, 11) state.
        weight: the output layer's columns for them, (in, n); a view for a contiguous range.
        bias: their biases, (n,).
    """

    indices: IndexArray
    weight: Float32Array
    bias: Float32Array

    def __len__(self) -> int:
        return len(self.indices)


class FrozenNetwork:
    """Inference-only float32 numpy copy of a ``DeepForgeNet``.

    It maps normalized inputs to normalized outputs (B, 1386), the flat (6, 21, 11) state.
    """

    def __init__(self, network: DeepForgeNet) -> None:
        config = network.config
        self.config = config
        self.n_points = layout.N_CONTOUR
        self.gru_hidden = config.gru_hidden
        self.kernel_size = config.kernel_size
        # Conv1d weight (out, in, k) as one im2col matrix (k * in, out): row k * in + c.
        self._conv = [(np.ascontiguousarray(_f32(m.weight).transpose(2, 1, 0).reshape(
            -1, m.out_channels)), _f32(m.bias)) for m in network.conv if isinstance(m, nn.Conv1d)]
        h = self.gru_hidden
        gru = network.gru
        self._w_ih = np.ascontiguousarray(_f32(gru.weight_ih_l0).T)  # (C, 3h), gates r, z, n
        self._b_ih = _f32(gru.bias_ih_l0)
        # One product per step gives [r, z pre-activations, W_hn h + b_hn] from the step's
        # state row [h, 1, input part of r and z]: hidden weight, hidden bias, identity.
        step = np.zeros((3 * h + 1, 3 * h), dtype=np.float32)
        step[:h] = _f32(gru.weight_hh_l0).T
        step[h] = _f32(gru.bias_hh_l0)
        step[h + 1:, :2 * h] = np.eye(2 * h, dtype=np.float32)
        self._w_step = step
        linears = [m for m in network.head if isinstance(m, nn.Linear)]
        first = _f32(linears[0].weight)
        n_sequence = self.n_points * h
        self._w1_contour = np.ascontiguousarray(first[:, :n_sequence].T)  # (512, H1)
        self._w1_strategy = np.ascontiguousarray(first[:, n_sequence:].T)  # (9, H1)
        self._b1 = _f32(linears[0].bias)
        # Later layers as (in, out) weights: y = x @ w + b. The output layer keeps the fields'
        # columns; the contour head's columns (if any) are kept apart.
        self._layers = [(np.ascontiguousarray(_f32(m.weight).T), _f32(m.bias))
                        for m in linears[1:]]
        weight, bias = self._layers[-1]
        self._layers[-1] = (np.ascontiguousarray(weight[:, :N_OUTPUTS]), bias[:N_OUTPUTS])
        self._contour_out = ((np.ascontiguousarray(weight[:, N_OUTPUTS:]), bias[N_OUTPUTS:])
                             if config.contour_head else None)
        self._scale = None
        if network.scale is not None:
            low, high = network.scale[0], network.scale[1]
            self._scale = (np.ascontiguousarray(_f32(low.weight).T), _f32(low.bias),
                           np.ascontiguousarray(_f32(high.weight).T), _f32(high.bias))
        self.n_outputs = N_OUTPUTS

    def output_subset(self, indices: npt.ArrayLike) -> OutputSubset:
        """The output-layer columns of some flat output indices (for ``decode``)."""
        index = np.asarray(indices, dtype=np.intp).reshape(-1)
        if len(index) == 0 or index.min() < 0 or index.max() >= self.n_outputs:
            raise ValueError(f"output indices must be a non-empty selection of 0..."
                             f"{self.n_outputs - 1}")
        weight, bias = self._layers[-1]
        first = int(index[0])
        if np.array_equal(index, np.arange(first, first + len(index))):
            # A contiguous range (field A spans whole rows of the grid): a view of the
            # weight, so its columns are the ones a full decode reads (shared cache lines).
            return OutputSubset(index, weight[:, first:first + len(index)],
                                bias[first:first + len(index)])
        return OutputSubset(index, np.ascontiguousarray(weight[:, index]), bias[index])

    # ------------------------------------------------------------------ parts
    def encode(self, contours: Float32Array) -> Float32Array:
        """(P, 3, 32) normalized contours -> (P, H1), through the conv and GRU branch.

        The result is the contour part of the first linear layer's pre-activation, its bias
        included.
        """
        p, n, pad = len(contours), self.n_points, self.kernel_size // 2
        x = np.asarray(contours, dtype=np.float32).transpose(0, 2, 1)  # (P, 32, channels)
        for weight, bias in self._conv:
            channels = x.shape[2]
            padded = np.zeros((p, n + 2 * pad, channels), dtype=np.float32)
            padded[:, pad:pad + n] = x
            # im2col: row (b, i) holds padded[b, i + k, c] at column k * channels + c.
            s0, s1, s2 = padded.strides
            windows = np.lib.stride_tricks.as_strided(
                padded, (p, n, self.kernel_size, channels), (s0, s1, s1, s2), writeable=False)
            x = windows.reshape(p * n, self.kernel_size * channels) @ weight
            x += bias
            np.maximum(x, 0.0, out=x)
            x = x.reshape(p, n, -1)
        sequence = self.gru(x)  # (P, 32 * hidden), point-major like torch's flatten
        if self.config.relu_after_gru:
            np.maximum(sequence, 0.0, out=sequence)
        out = product(sequence, self._w1_contour)
        out += self._b1
        return out

    def gru(self, x: Float32Array) -> Float32Array:
        """torch.nn.GRU (one layer, batch_first, h_0 = 0) over (P, 32, C) -> (P, 32 * hidden).

        torch's equations: r, z = sigmoid(W_i{r,z} x + b_i{r,z} + W_h{r,z} h + b_h{r,z}),
        n = tanh(W_in x + b_in + r * (W_hn h + b_hn)), h' = n + z * (h - n).
        """
        p, n, h = len(x), self.n_points, self.gru_hidden
        gates_in = (x.reshape(p * n, -1) @ self._w_ih).reshape(p, n, 3 * h)
        gates_in += self._b_ih
        gates_in = gates_in.transpose(1, 0, 2)  # time-major (32, P, 3h)
        # state[t] = [h_t, 1, input part of r and z at step t], h_0 = 0.
        state = np.zeros((n + 1, p, 3 * h + 1), dtype=np.float32)
        state[:, :, h] = 1.0
        state[:n, :, h + 1:] = gates_in[:, :, :2 * h]
        input_n = np.ascontiguousarray(gates_in[:, :, 2 * h:])
        gates = np.empty((p, 3 * h), dtype=np.float32)
        rz, hidden_n = gates[:, :2 * h], gates[:, 2 * h:]
        reset, update = gates[:, :h], gates[:, h:2 * h]
        new = np.empty((p, h), dtype=np.float32)
        step = np.empty((p, h), dtype=np.float32)
        hs = state[:, :, :h]
        w_step = self._w_step
        dot, add, multiply, subtract, tanh = np.dot, np.add, np.multiply, np.subtract, np.tanh
        # Python's per-call overhead is most of a step at batch 1: no indexing in the loop, and
        # the outputs passed positionally (the last argument; keywords cost ~10 % here).
        for row, h_prev, h_next, input_t in zip(state[:-1], hs[:-1], hs[1:], input_n,
                                                strict=True):
            dot(row, w_step, gates)
            expit(rz, rz)
            multiply(reset, hidden_n, new)
            add(new, input_t, new)
            tanh(new, new)
            subtract(h_prev, new, step)
            multiply(step, update, step)
            add(new, step, h_next)
        return np.ascontiguousarray(hs[1:].transpose(1, 0, 2)).reshape(p, n * h)

    def strategy_part(self, strategy: Float32Array) -> Float32Array:
        """(M, 9) normalized strategy -> (M, H1): its share of the first layer's pre-activation."""
        return np.asarray(strategy, dtype=np.float32).reshape(-1, N_STRATEGY) @ self._w1_strategy

    def hidden(self, pre_activation: Float32Array) -> Float32Array:
        """(M, H1) first-layer pre-activation -> (M, H_last) the last hidden layer.

        This is everything but the output layer (the last hidden layer after its ReLU).
        ``pre_activation`` is overwritten.
        """
        x = np.maximum(pre_activation, 0.0, out=pre_activation)
        for weight, bias in self._layers[:-1]:
            x = product(x, weight)
            x += bias
            np.maximum(x, 0.0, out=x)
        return x

    def output(self, hidden: Float32Array, outputs: OutputSubset | None = None
               ) -> Float32Array:
        """(M, H_last) last hidden layer -> (M, 1386) normalized outputs.

        With an ``OutputSubset``, (M, n): only those columns of the output layer are computed.
        """
        weight, bias = self._layers[-1] if outputs is None else (outputs.weight, outputs.bias)
        out = product(hidden, weight)
        out += bias
        return out

    def heads(self, hidden: Float32Array
              ) -> tuple[Float32Array, Float32Array, Float32Array]:
        """(M, H_last) last hidden layer -> the contour and scale heads (normalized).

        Returns:
            (M, 32) the next contour, (M, 1386) the fields' Laplace scales and (M, 32) the
            contour's (softplus + floor, as ``DeepForgeNet.forward_all``).

        Raises:
            ValueError: the network has no such heads.
        """
        if self._contour_out is None or self._scale is None:
            raise ValueError("this network has no contour and scale heads (train it with "
                             "--uncertainty)")
        weight, bias = self._contour_out
        contour = product(hidden, weight)
        contour += bias
        w_low, b_low, w_high, b_high = self._scale
        raw = product(product(hidden, w_low) + b_low, w_high)
        raw += b_high
        # softplus, stable for both signs: max(x, 0) + log1p(exp(-|x|))
        scale = np.maximum(raw, 0.0) + np.log1p(np.exp(-np.abs(raw)))
        scale += np.float32(SCALE_FLOOR)
        return contour, scale[:, :N_OUTPUTS], scale[:, N_OUTPUTS:]

    def decode(self, pre_activation: Float32Array, outputs: OutputSubset | None = None
               ) -> Float32Array:
        """``output(hidden(pre_activation), outputs)``; ``pre_activation`` is overwritten."""
        return self.output(self.hidden(pre_activation), outputs)

    def forward(self, contours: Float32Array, strategy: Float32Array) -> Float32Array:
        """(B, 3, 32) normalized contours, (B, 9) normalized strategy -> (B, 1386)."""
        if contours.shape[1:] != (N_CONTOURS, layout.N_CONTOUR) or len(strategy) != len(
                contours):
            raise ValueError(f"inputs must be (B, 3, 32) and (B, 9), got {contours.shape} "
                             f"and {strategy.shape}")
        pre = self.encode(contours)
        pre += self.strategy_part(strategy)
        return self.decode(pre)


class BlasThreads:
    """Sets the thread count of numpy's BLAS for the duration of a call, then restores it.

    The BLAS libraries are found once (threadpoolctl scans the loaded libraries: milliseconds);
    ``set`` then reads each one's count (a C call, under a microsecond) and switches only those
    that differ; ``restore`` undoes it. Like ``torch.set_num_threads`` the setting is
    process-global while it lasts: other threads calling the BLAS meanwhile see it too.
    """

    def __init__(self) -> None:
        self._controllers = ThreadpoolController().select(user_api="blas").lib_controllers

    def set(self, threads: int | None) -> list[tuple[Any, int]]:
        """Set ``threads`` (None: leave alone); returns what ``restore`` needs."""
        if threads is None:
            return []
        changed = [(c, n) for c in self._controllers if (n := c.get_num_threads()) != threads]
        for controller, _ in changed:
            controller.set_num_threads(threads)
        return changed

    @staticmethod
    def restore(changed: list[tuple[Any, int]]) -> None:
        """Put back the thread counts that ``set`` changed."""
        for controller, previous in changed:
            controller.set_num_threads(previous)
