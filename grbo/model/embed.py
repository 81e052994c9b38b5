"""Embedding blocks of the SMART decoder (reference section 3.1): MLP embedding, MLP layer and a
Fourier embedding with learnable frequencies, plus the shared weight initialisation."""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from grbo.model.gather import weighted_rows

_ROW_CHUNK = 4096  # rows per chunk of the Fourier features (measured best on CPU, 2k-8k)
MLP_EMBED_WIDTH = 128  # first hidden width of MLPEmbedding, fixed even when h = 64 (as in CAT-K)
# verified edge tables (``FourierEmbedding.verified_table``): largest midpoint interpolation error
# summed over components / RMS of the values. 1e-4 keeps a nano's logits within ~1e-5 of their
# spread of the exact ones (float32 rounding alone: ~3e-6), see docs/model.md
TABLE_TOLERANCE = 1e-4
MIN_TABLE_SIZE, MAX_TABLE_SIZE = 1024, 1 << 17


def parameter_versions(params: Iterable[Tensor]) -> tuple[tuple[int, int], ...]:
    """(storage, in-place version) of each tensor: a cache key that changes when any of them is
    replaced or updated in place (an optimiser step, ``load_state_dict``)."""
    return tuple((p.data_ptr(), p._version) for p in params)


class MLPEmbedding(nn.Sequential):
    """Linear(in, 128) - LN - ReLU - Linear(128, h) - LN - ReLU - Linear(h, h). [..., in] -> [..., h]."""

    def __init__(self, in_dim: int, hidden_dim: int) -> None:
        w = MLP_EMBED_WIDTH
        super().__init__(nn.Linear(in_dim, w), nn.LayerNorm(w), nn.ReLU(inplace=True),
                         nn.Linear(w, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU(inplace=True),
                         nn.Linear(hidden_dim, hidden_dim))


class MLPLayer(nn.Sequential):
    """Linear(in, h) - LN - ReLU - Linear(h, out). [..., in] -> [..., out]."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU(inplace=True),
                         nn.Linear(hidden_dim, out_dim))


class FourierEmbedding(nn.Module):
    """Fourier features of a D-component continuous vector with learnable frequencies.

    Each component x_d gets F frequencies f_d: [cos(2 pi f_d x_d), sin(2 pi f_d x_d), x_d]
    (2F + 1 values) -> Linear(2F+1, h) - LN - ReLU - Linear(h, h), one MLP per component (run as
    one batched matmul); the D results are summed, optional categorical embeddings ([..., h]
    each) are added, then LN - ReLU - Linear(h, h). Input [..., D] -> [..., h].
    """

    def __init__(self, input_dim: int, hidden_dim: int, num_freq_bands: int) -> None:
        super().__init__()
        d, h, n = input_dim, hidden_dim, 2 * num_freq_bands + 1
        self.input_dim, self.hidden_dim = d, h
        self.freqs = nn.Embedding(d, num_freq_bands)
        self.w1 = nn.Parameter(torch.empty(d, n, h))
        self.b1 = nn.Parameter(torch.zeros(d, h))
        self.ln_weight = nn.Parameter(torch.ones(d, h))
        self.ln_bias = nn.Parameter(torch.zeros(d, h))
        self.w2 = nn.Parameter(torch.empty(d, h, h))
        self.b2 = nn.Parameter(torch.zeros(d, h))
        self.out = nn.Sequential(nn.LayerNorm(h), nn.ReLU(inplace=True), nn.Linear(h, h))
        self.reset_component_mlps()

    def reset_component_mlps(self) -> None:
        """Xavier-uniform per component (each [n, h] slice is one Linear layer's weight)."""
        for w in (self.w1, self.w2):
            fan_in, fan_out = w.shape[1], w.shape[2]
            bound = math.sqrt(6.0 / (fan_in + fan_out))
            nn.init.uniform_(w, -bound, bound)
        nn.init.zeros_(self.b1)
        nn.init.zeros_(self.b2)
        nn.init.ones_(self.ln_weight)
        nn.init.zeros_(self.ln_bias)

    def forward(self, x: Tensor, categorical: list[Tensor] | None = None,
                table: FourierTable | None = None) -> Tensor:
        """x [..., D], categorical [..., h] each (broadcastable) -> [..., h]. With ``table`` (from
        ``tabulate``) the per-component MLPs are read off the table by linear interpolation
        instead of being evaluated (an approximation, see ``ModelConfig.edge_table_size``)."""
        lead = x.shape[:-1]
        flat = x.reshape(-1, self.input_dim)  # [E, D]
        cats = [c.expand(*lead, self.hidden_dim).reshape(-1, self.hidden_dim) for c in categorical or ()]
        # chunked over rows: small intermediates stay in cache and are recycled by the allocator;
        # under autograd a table is read in one piece (the backward of each chunk's lookup would
        # zero-fill and add a gradient of the whole table: 1.5x slower at 16 chunks)
        step = _ROW_CHUNK if table is None or not torch.is_grad_enabled() else max(1, flat.shape[0])
        if not torch.is_grad_enabled() and flat.shape[0] > step:  # chunks written in place (no concatenation)
            res = flat.new_empty(flat.shape[0], self.hidden_dim, dtype=self.w2.dtype)
            for i in range(0, flat.shape[0], step):
                self._rows(flat[i:i + step], [c[i:i + step] for c in cats], table, out=res[i:i + step])
            return res.reshape(*lead, self.hidden_dim)
        parts = [self._rows(flat[i:i + step], [c[i:i + step] for c in cats], table)
                 for i in range(0, flat.shape[0], step)]
        if not parts:  # no rows (e.g. no edges at all)
            parts = [self.out(flat.new_zeros(0, self.hidden_dim, dtype=self.w2.dtype))]
        return (torch.cat(parts, 0) if len(parts) != 1 else parts[0]).reshape(*lead, self.hidden_dim)

    def _rows(self, x: Tensor, cats: list[Tensor], table: FourierTable | None, out: Tensor | None = None) -> Tensor:
        """x [E, D] (one chunk), cats [E, h] each -> [E, h] (written into ``out`` when given: no
        autograd; the same kernels as ``self.out``, so the same values)."""
        s = self._components(x) if table is None else table.lookup(x) + self.b2.sum(0)
        for c in cats:
            s = s + c
        if out is None:
            return self.out(s)
        norm, _, lin = self.out
        hid = F.layer_norm(s, norm.normalized_shape, norm.weight, norm.bias, norm.eps).relu_()
        return torch.addmm(lin.bias, hid, lin.weight.t(), out=out)

    def _hidden(self, xd: Tensor, d: int) -> Tensor:
        """Hidden layer of component d's MLP: xd [E, 1] -> ReLU(LN(Linear(features))) [E, h].
        The first Linear is split into its cos, sin and raw-value columns (no concatenated
        features); out-of-place ops only, so that autocast can cast every matmul."""
        nf = self.freqs.weight.shape[1]
        # angles in float32 whatever the weights' dtype (bf16 would lose whole radians at 20 m)
        angle = xd.float() * (self.freqs.weight[d].float() * (2 * math.pi))  # [E, F]
        w1 = self.w1[d]  # [2F+1, h]
        dt = w1.dtype
        hid = torch.addmm(torch.addcmul(self.b1[d], xd.to(dt), w1[2 * nf]), angle.cos().to(dt), w1[:nf])
        hid = torch.addmm(hid, angle.sin().to(dt), w1[nf:2 * nf])
        return F.layer_norm(hid, (self.hidden_dim,), self.ln_weight[d], self.ln_bias[d]).relu_()

    def _components(self, x: Tensor) -> Tensor:
        """x [E, D] -> sum over components of the per-component MLPs (incl. biases), [E, h]."""
        out = self.b2.sum(0)
        for d in range(self.input_dim):
            out = torch.addmm(out, self._hidden(x[:, d:d + 1], d), self.w2[d])
        return out

    def tabulate(self, lo: list[float], hi: list[float], size: int) -> FourierTable:
        """Each component's MLP output (without its bias) on ``size`` evenly spaced points of
        [lo_d, hi_d] (units of the inputs). Differentiable: gradients of lookups reach the
        parameters through the table."""
        if len(lo) != self.input_dim or len(hi) != self.input_dim or size < 2:
            raise ValueError(f"tabulate: need {self.input_dim} ranges and size >= 2, got {lo}, {hi}, {size}")
        lo_t, hi_t = self._range(lo, hi)
        if torch.is_grad_enabled() and self.w1.requires_grad:
            # keep only the table for backward, not the grid MLPs' intermediates (12 [D, size, h]
            # tensors: more than the table's edges would save at 16k points)
            vals = checkpoint(self._grid_values, lo_t, hi_t, size, 0.0, use_reentrant=False)
        else:
            vals = self._grid_values(lo_t, hi_t, size, 0.0)
        return FourierTable(vals, lo_t, hi_t)

    def verified_table(self, lo: list[float], hi: list[float], tol: float = TABLE_TOLERANCE,
                       max_size: int = MAX_TABLE_SIZE, rows: int | None = None) -> FourierTable | None:
        """A power-of-two table whose interpolation error (``table_error``) is at most ``tol``, or
        None when even ``max_size`` points are off by more (then evaluate exactly). The first try
        has ``MIN_TABLE_SIZE`` points, or the size that the previous call settled on (parameters
        change little between calls); a failed try's error sets the next size (the error falls like
        1 / size: the ReLU kinks dominate). In bfloat16 (``SmartPolicy.cast``) the bar is that of its
        own rounding (16 eps). Without autograd the table is cached until a parameter changes (same
        tensors, same versions). ``rows``: how many edges it would serve; under autograd (no cache) a
        table that would cost more to build and check than those edges' exact evaluation (fewer than
        2 rows per grid point) is not built (None). Once no table of ``max_size`` points was accurate
        enough, later calls go straight to exact evaluation."""
        if self.w1.dtype != torch.float32:  # a low-precision copy: its own rounding sets the bar
            tol = max(tol, 16 * torch.finfo(self.w1.dtype).eps)
        cacheable = not (torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters()))
        key = None
        if cacheable:
            key = (tuple(lo), tuple(hi), tol, max_size, parameter_versions(self.parameters()))
            cached = self.__dict__.get("_verified")
            if cached is not None and cached[0] == key:
                return cached[1]
        size, table = min(max_size, self.__dict__.get("_verified_size", MIN_TABLE_SIZE)), None
        if self.__dict__.get("_verified_failed") or (not cacheable and rows is not None and rows < 2 * size):
            return None
        while True:
            cand = self.tabulate(lo, hi, size)
            err = self.table_error(cand)
            if err <= tol:
                table = cand
                break
            if size >= max_size:
                break
            size = min(max_size, max(2 * size, 1 << math.ceil(math.log2(size * err / tol))))
        self.__dict__["_verified_size"] = size  # next call (e.g. after an update) starts here
        self.__dict__["_verified_failed"] = table is None
        if cacheable:
            self.__dict__["_verified"] = (key, table)
        return table

    def table_error(self, table: FourierTable) -> float:
        """Interpolation error of ``table``: sum over components of the largest deviation at the
        cell midpoints (where linear interpolation errs most), relative to the RMS of its values."""
        d, s, lo, hi = self.input_dim, table.size, table.lo, table.hi
        with torch.no_grad():
            vals = table.vals.view(d, s, -1).float()
            mid = self._grid_values(lo, hi, s, 0.5)[:, :-1].float()  # [D, S - 1, h]
            err = (mid - 0.5 * (vals[:, :-1] + vals[:, 1:])).abs().amax(dim=(1, 2)).sum()
            return float(err / vals.square().mean().sqrt().clamp(min=1e-30))

    def _range(self, lo: list[float], hi: list[float]) -> tuple[Tensor, Tensor]:
        dev = self.w1.device  # float32 grid whatever the weights' dtype
        return (torch.tensor(lo, dtype=torch.float32, device=dev), torch.tensor(hi, dtype=torch.float32, device=dev))

    def _grid_values(self, lo: Tensor, hi: Tensor, size: int, shift: float) -> Tensor:
        """Component MLP outputs (without bias) at lo + (hi - lo) (i + shift) / (size - 1), i < size:
        -> [D, size, h]."""
        steps = (torch.arange(size, device=lo.device, dtype=torch.float32) + shift) / (size - 1)
        grid = lo + (hi - lo) * steps.unsqueeze(1)  # [size, D]
        return torch.stack([self._hidden(grid[:, d:d + 1], d) @ self.w2[d] for d in range(self.input_dim)])


class VerifiedTable:
    """A ``FourierEmbedding.verified_table`` over [lo, hi], built when the number of edges it would
    serve is known (``resolve``): small batches evaluate exactly instead."""

    def __init__(self, emb: FourierEmbedding, lo: list[float], hi: list[float]) -> None:
        self.emb, self.lo, self.hi = emb, lo, hi

    def resolve(self, rows: int) -> FourierTable | None:
        return self.emb.verified_table(self.lo, self.hi, rows=rows)


class FourierTable:
    """Per-component values of a ``FourierEmbedding`` on a uniform grid, read by linear
    interpolation. vals [D, S, h]; lo, hi [D] grid ends; inputs outside are clamped to them."""

    def __init__(self, vals: Tensor, lo: Tensor, hi: Tensor) -> None:
        d, s, h = vals.shape
        self.size, self.lo, self.hi, self.scale = s, lo, hi, (s - 1) / (hi - lo)
        self.vals = vals.reshape(d * s, h)  # component c's grid point i is row c * S + i
        self.offset = torch.arange(d, device=vals.device) * s

    def covers(self, x: Tensor) -> Tensor:
        """x [E, D] -> [E] bool, rows inside the grid's range in every component (``lookup`` clamps
        the others to the grid ends: evaluate them exactly)."""
        xf = x.float()
        return ((xf >= self.lo) & (xf <= self.hi)).all(-1)

    def lookup(self, x: Tensor) -> Tensor:
        """x [E, D] -> sum over components of the interpolated values [E, h].

        One fused ``embedding_bag``: each row sums its 2 D grid rows (the two ends of its cell per
        component) weighted (1 - frac, frac), without materialising the [E, D, h] values."""
        u = ((x.float() - self.lo) * self.scale).clamp(0, self.size - 1)
        i0 = u.floor().clamp(max=self.size - 2)
        frac = u - i0
        rows = i0.long() + self.offset  # [E, D]
        idx = torch.stack([rows, rows + 1], -1).reshape(x.shape[0], -1)  # [E, 2D]
        w = torch.stack([1 - frac, frac], -1).reshape(x.shape[0], -1).to(self.vals.dtype)
        return weighted_rows(self.vals, idx, w)


def init_weights(module: nn.Module) -> None:
    """Reference initialisation: Xavier-uniform linear weights, zero biases, LayerNorm (1, 0),
    embedding tables N(0, 0.02). Apply with ``model.apply(init_weights)``."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
    elif isinstance(module, FourierEmbedding):
        module.reset_component_mlps()
