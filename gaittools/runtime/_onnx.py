"""The ``onnx`` kernel backend: each step's critical path as ONE ONNX Runtime call.

The numpy kernels (:mod:`gaittools.runtime._kernels`) are bound by the number of numpy calls a step
makes (about one microsecond each, whatever the size of these small arrays): the Transformer's step
is about 100 of them. This backend keeps the numpy kernel's state, its bookkeeping and its idle-time
work (:meth:`Kernel.prepare`, :meth:`Kernel.warm`), and runs what a sample's latency must include,
from the new token to ``[sin, cos, τ̇]``, as one ONNX Runtime session on one thread: the same
operations, fused by the runtime (LayerNorm, GELU, matmul + bias) and dispatched from C++. It is the
CPU analogue of the paper's split (the fixed layers in TensorRT, LoRA in PyTorch): the frozen
weights are constants of the exported graph; the adapted suffix weights are graph INPUTS bound to
buffers that :meth:`Kernel.set_suffix_weights` overwrites in place, so a swap-in needs no re-export.

The graph is exported once per kernel with ``torch.onnx.export`` (the TorchScript exporter: no
extra exporter dependency beyond ``onnx``) from a torch transcription of the numpy kernel's step, and
the session's inputs and outputs are bound once (``io_binding`` over the kernel's own arrays: no copy
per step). Results equal the numpy kernel's to float rounding (tested within 1e-5 against the
windowed model, as every backend). Needs the optional packages ``onnx`` and ``onnxruntime``
(``pip install 'gaittools[onnx]'``); without them the backend raises a :class:`KernelError` that says
so. Only the Transformer has an onnx form: the TCN's and the LSTM's numpy steps are 25 and 64 µs
(``benchmarks/bench_runtime.py``), already far inside the budget, so a second runtime would buy them
little.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gaittools.runtime._kernels import ONNX_ARCHS, KernelError, TransformerKernel


def _runtime():
    try:
        import onnx  # noqa: F401  (torch.onnx.export needs it to serialize the graph)
        import onnxruntime as ort
    except ImportError as e:  # pragma: no cover - exercised only without the extra
        raise KernelError("backend 'onnx' needs the optional packages onnx and onnxruntime: "
                          "pip install 'gaittools[onnx]'") from e
    return ort


class _Session:
    """An ONNX Runtime session of ``module`` on one thread with its inputs and outputs bound to
    numpy arrays (shared memory: writing an input array changes the next :meth:`run`; each run
    writes the output arrays in place)."""

    def __init__(self, module: nn.Module, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]) -> None:
        ort = _runtime()
        for name, a in {**inputs, **outputs}.items():
            if a.dtype != np.float32 or not a.flags.c_contiguous:
                raise KernelError(f"onnx session: array {name!r} must be C-contiguous float32")
        buf = io.BytesIO()
        example = tuple(torch.from_numpy(a.copy()) for a in inputs.values())
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(module, example, buf, input_names=list(inputs), output_names=list(outputs),
                              dynamo=False, opset_version=17)
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        self.session = ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])
        self._arrays = {**inputs, **outputs}  # the bound memory stays alive with the session
        self._binding = self.session.io_binding()
        graph_inputs = {i.name for i in self.session.get_inputs()}
        for name, a in inputs.items():
            if name in graph_inputs:  # an input the graph does not read is dropped by the exporter
                self._binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(a))
        for name, a in outputs.items():
            self._binding.bind_ortvalue_output(name, ort.OrtValue.ortvalue_from_numpy(a))
        self.run = lambda: self.session.run_with_iobinding(self._binding)


def _ln(x: torch.Tensor, eps: float) -> torch.Tensor:
    return F.layer_norm(x, (x.shape[-1],), None, None, eps)


class _TransformerStep(nn.Module):
    """Torch transcription of :class:`TransformerKernel`'s step after the new token's input row:
    ``(e, qkv_prev, *suffix weights) → (ctx, out)``, with the kernel's folded frozen weights as
    constants (buffers) and the suffix targets, transposed, as inputs."""

    def __init__(self, k: TransformerKernel) -> None:
        super().__init__()
        self.d, self.nh, self.dh, self.n_layers = k.d, k.n_heads, k.d_head, k.n_layers
        self.eps1 = [lay["eps1"] for lay in k.layers]
        self.eps2 = [lay["eps2"] for lay in k.layers]
        self.eps_f = k.eps_f
        for i, lay in enumerate(k.layers):
            for n in ("wqkvT", "bqkv", "bo", "w1T", "b1", "b2"):
                self.register_buffer(f"{n}{i}", torch.from_numpy(lay[n].copy()))
        self.register_buffer("head_wT", torch.from_numpy(k.head_wT.copy()))
        self.register_buffer("head_b", torch.from_numpy(k.head_b.copy()))

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        nh, dh = self.nh, self.dh
        qh = q.reshape(q.shape[0], nh, dh).transpose(0, 1)
        kh = k.reshape(k.shape[0], nh, dh).permute(1, 2, 0)
        vh = v.reshape(v.shape[0], nh, dh).transpose(0, 1)
        return torch.softmax(qh @ kh, dim=-1).matmul(vh).transpose(0, 1).reshape(q.shape[0], self.d)

    def _finish(self, i: int, ctx, resid, wo, w2):
        z = ctx @ wo + resid + getattr(self, f"bo{i}")
        y = _ln(z, self.eps2[i]) @ getattr(self, f"w1T{i}") + getattr(self, f"b1{i}")
        return z + F.gelu(y) @ w2 + getattr(self, f"b2{i}")

    def forward(self, e: torch.Tensor, qkv_prev: torch.Tensor, *ws: torch.Tensor):
        d = self.d
        qkv_last = _ln(e[-1:], self.eps1[0]) @ self.wqkvT0 + self.bqkv0
        qkv = torch.cat([qkv_prev, qkv_last])
        if self.n_layers == 1:
            ctx = self._attend(qkv_last[:, :d], qkv[:, d:2 * d], qkv[:, 2 * d:])
            z = self._finish(0, ctx, e[-1:], ws[0], ws[1])
        else:
            ctx = self._attend(qkv[:, :d], qkv[:, d:2 * d], qkv[:, 2 * d:])
            z = self._finish(0, ctx, e, ws[0], ws[1])
        for i in range(1, self.n_layers):
            zn = _ln(z, self.eps1[i])
            w, b = getattr(self, f"wqkvT{i}"), getattr(self, f"bqkv{i}")
            if i == self.n_layers - 1:  # only the last token's query, attention row and feed-forward
                kv = zn @ w[:, d:] + b[d:]
                q = zn[-1:] @ w[:, :d] + b[:d]
                z = self._finish(i, self._attend(q, kv[:, :d], kv[:, d:]), z[-1:], ws[2 * i], ws[2 * i + 1])
            else:
                qkv = zn @ w + b
                z = self._finish(i, self._attend(qkv[:, :d], qkv[:, d:2 * d], qkv[:, 2 * d:]), z,
                                 ws[2 * i], ws[2 * i + 1])
        out = _ln(z[-1:], self.eps_f) @ self.head_wT + self.head_b
        return ctx, out.reshape(-1)


class OnnxTransformerKernel(TransformerKernel):
    """:class:`TransformerKernel` whose step after the new token's input row (layer 0's last q/k/v
    row, every attention, feed-forward and LayerNorm the output needs, the head) is one ONNX Runtime
    call; :meth:`prepare`, the ring buffers and the token projection stay in numpy. :meth:`push`
    computes the output too: :meth:`suffix` of the prefix it just returned is a copy of it (of any
    other prefix, the numpy suffix)."""

    backend = "onnx"

    def __init__(self, model: nn.Module) -> None:
        self._session = None
        super().__init__(model)
        d = self.d
        self._wbuf = {name: np.ascontiguousarray(w.T) for name, w in self._suffix_w.items()}
        rows = self.n_tokens if self.n_layers > 1 else 1
        self._ctx = np.zeros((rows, d), dtype=np.float32)
        self._out = np.zeros(3, dtype=np.float32)
        self._last_h: np.ndarray | None = None
        self._session = self._build()

    def _build(self) -> _Session:
        # bound once: self._e and self._qkv are allocated per kernel and only written in place
        ins = {"e": self._e, "qkv_prev": self._qkv[:-1]}
        for i in range(self.n_layers):
            for t in ("attn.out_proj", "ff.linear2"):
                ins[f"w{i}_{t.split('.')[-1]}"] = self._wbuf[f"layers.{i}.{t}"]
        return _Session(_TransformerStep(self), ins, {"ctx": self._ctx, "out": self._out})

    def reset(self) -> None:
        if self._session is None:  # during construction: allocate the bound arrays
            super().reset()
            return
        e, qkv = self._e, self._qkv  # keep the bound memory: zero it instead of reallocating
        super().reset()
        e[:] = 0.0
        qkv[:] = 0.0
        self._e, self._qkv = e, qkv
        self._last_h = None

    def _assign(self, name: str, w: np.ndarray) -> None:
        super()._assign(name, w)
        if self._session is not None:
            np.copyto(self._wbuf[name], w.T)
            self._last_h = None

    def push(self, x: np.ndarray) -> np.ndarray | None:
        if not self._push_token(x):
            return None
        e = self._e
        self._session.run()
        h = np.concatenate([self._ctx, e if self.n_layers > 1 else e[-1:]], axis=-1)
        self._last_h = h
        return h

    def suffix(self, h: np.ndarray) -> np.ndarray:
        if h is self._last_h:
            return self._out.copy()
        return super().suffix(h)


def build_onnx_kernel(model: nn.Module) -> TransformerKernel:
    """The ``onnx`` kernel of ``model`` (see the module docstring)."""
    arch = getattr(model, "arch", "")
    if arch not in ONNX_ARCHS:
        raise KernelError(f"backend 'onnx': offered for {list(ONNX_ARCHS)} only, got {arch!r} (its numpy "
                          "kernel is the fast one)")
    return OnnxTransformerKernel(model)
