//! Fused operations with their own backward, for the CPU: the linear layer, GELU (tanh form),
//! layer norm, and GPT-2's causal attention core. Each replaces a chain of candle operations
//! whose backward allocates, zeroes and adds a gradient buffer per step (candle accumulates
//! every gradient into a fresh zero tensor); each is tested against that chain (`tests` below).
//!
//! Inputs are made contiguous first. The loops run on candle's own CPU worker pool (a second
//! pool beside it, whose threads would spin too, measured slower on two cores), compiled for
//! AVX2 + FMA when the CPU has them. On other devices (CUDA) each function falls back to
//! candle's operations.

mod block;

pub use block::{Gpt2Block, gpt2_block};

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

fn slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        return Err(candle_core::Error::Msg(format!("{op} takes f32 tensors")));
    };
    let (start, end) = l.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg(format!("{op} takes contiguous tensors")))?;
    Ok(&v[start..end])
}

/// Rows per parallel task: enough work to be worth a thread hand-off.
fn chunk_rows(width: usize) -> usize {
    (16_384 / width.max(1)).max(1)
}

/// `e^x` for f32: `x = k ln 2 + r` with `ln 2` split in two (Cody–Waite) so `r` is exact, and
/// a degree-7 Taylor polynomial for `e^r`, `|r| ≤ ln 2 / 2`: relative error below 1e-7,
/// branch-free so the loops vectorise.
#[inline(always)]
fn fast_exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest by adding and taking away 1.5 · 2^23 (no libm call: it vectorises).
    const ROUND: f32 = 12_582_912.0;
    let k = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = (x - k * 0.693_145_75) - k * 1.428_606_8e-6;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // SAFETY: `k` is an integer in [-126, 127] after the clamp, so the conversion is exact.
    p * f32::from_bits(((unsafe { k.to_int_unchecked::<i32>() } + 127) << 23) as u32)
}

/// `tanh` from [`fast_exp`]: `1 - 2 / (e^{2x} + 1)`, exact at the limits.
#[inline(always)]
fn fast_tanh(x: f32) -> f32 {
    1.0 - 2.0 / (fast_exp(2.0 * x) + 1.0)
}

const GELU_C: f32 = 0.797_884_6; // √(2/π)
const GELU_A: f32 = 0.044_715;

struct Gelu;
struct GeluGrad;

#[inline(always)]
fn gelu_rows(x: &[f32], y: &mut [f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y = 0.5 * x * (1.0 + fast_tanh(GELU_C * (x + GELU_A * x * x * x)));
    }
}

#[inline(always)]
fn gelu_grad_rows(x: &[f32], g: &[f32], dx: &mut [f32]) {
    for ((d, &x), &g) in dx.iter_mut().zip(x).zip(g) {
        let t = fast_tanh(GELU_C * (x + GELU_A * x * x * x));
        let du = GELU_C * (1.0 + 3.0 * GELU_A * x * x);
        *d = g * (0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du);
    }
}

/// GELU of every element, on the worker pool.
fn gelu_fwd(x: &[f32]) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    par_chunks(&mut y, 16_384, |k, y| {
        wide(
            #[inline(always)]
            || gelu_rows(&x[k * 16_384..], y),
        )
    });
    y
}

/// The gradient at `x` of GELU, given the gradient `g` at its output.
fn gelu_bwd(x: &[f32], g: &[f32]) -> Vec<f32> {
    let mut dx = vec![0f32; x.len()];
    par_chunks(&mut dx, 16_384, |k, dx| {
        wide(
            #[inline(always)]
            || gelu_grad_rows(&x[k * 16_384..], &g[k * 16_384..], dx),
        )
    });
    dx
}

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "fused-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        Ok((CpuStorage::F32(gelu_fwd(slice(s, l, self.name())?)), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(&grad.contiguous()?, &GeluGrad)?))
    }
}

impl CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "fused-gelu-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        Ok((CpuStorage::F32(gelu_bwd(slice(s1, l1, self.name())?, slice(s2, l2, self.name())?)), l1.shape().clone()))
    }
}

/// GELU, tanh form (GPT-2's `gelu_new`).
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if !x.device().is_cpu() {
        return x.gelu();
    }
    x.contiguous()?.apply_op1(Gelu)
}

struct LayerNormOp {
    eps: f32,
}

struct LayerNormGrad {
    eps: f32,
}

/// Mean and 1/σ of one row, summed in eight independent lanes: a plain sum is one chain of
/// dependent additions, which kept the layer norms at an eighth of a step.
#[inline(always)]
fn moments(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = sum_of(x) / n;
    let mut lanes = [0f32; 8];
    let chunks = x.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().map(|v| (v - mean) * (v - mean)).sum();
    for c in chunks {
        for k in 0..8 {
            lanes[k] += (c[k] - mean) * (c[k] - mean);
        }
    }
    let var = (lanes.iter().sum::<f32>() + tail) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

#[inline(always)]
fn layer_norm_rows(x: &[f32], w: &[f32], b: &[f32], eps: f32, y: &mut [f32]) {
    let d = w.len();
    for (y, x) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
        let (mean, rstd) = moments(x, eps);
        for k in 0..d {
            y[k] = (x[k] - mean) * rstd * w[k] + b[k];
        }
    }
}

/// Rows of dx, and into `acc` the sums of dw (first `d`) and db (next `d`), accumulated in
/// f64: they add up thousands of terms of both signs.
#[inline(always)]
fn layer_norm_grad_rows(x: &[f32], w: &[f32], g: &[f32], eps: f32, dx: &mut [f32], acc: &mut [f32]) {
    let d = w.len();
    let (mut gw, mut xh, mut sums) = (vec![0f32; d], vec![0f32; d], vec![0f64; 2 * d]);
    for ((dx, x), g) in dx.chunks_exact_mut(d).zip(x.chunks_exact(d)).zip(g.chunks_exact(d)) {
        let (mean, rstd) = moments(x, eps);
        for k in 0..d {
            let xhat = (x[k] - mean) * rstd;
            gw[k] = g[k] * w[k];
            xh[k] = xhat;
            sums[k] += (g[k] * xhat) as f64;
            sums[d + k] += g[k] as f64;
        }
        let (m1, m2) = (sum_of(&gw) / d as f32, dot(&gw, &xh) / d as f32);
        for k in 0..d {
            let xhat = (x[k] - mean) * rstd;
            dx[k] = rstd * (gw[k] - m1 - xhat * m2);
        }
    }
    for (a, s) in acc.iter_mut().zip(sums) {
        *a = s as f32;
    }
}

/// Layer norm of every `w.len()`-wide row of `x`, on the worker pool.
fn layer_norm_fwd(x: &[f32], w: &[f32], b: &[f32], eps: f32) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    let rows = chunk_rows(w.len()) * w.len();
    par_chunks(&mut y, rows, |k, y| {
        wide(
            #[inline(always)]
            || layer_norm_rows(&x[k * rows..], w, b, eps, y),
        )
    });
    y
}

/// The layer norm's gradients given `g` at its output: `dx` into `dx`, and `dw` then `db`
/// into `sums` (`2 · w.len()`).
fn layer_norm_bwd(x: &[f32], w: &[f32], g: &[f32], eps: f32, dx: &mut [f32], sums: &mut [f32]) {
    let d = w.len();
    let rows = chunk_rows(d) * d;
    // Per chunk of rows: dx, and partial sums of dw and db, added up at the end.
    let chunks = x.len().div_ceil(rows);
    let mut partial = vec![0f32; chunks * 2 * d];
    let (dx_out, part_out) = (Shared(dx.as_mut_ptr()), Shared(partial.as_mut_ptr()));
    par_items(chunks, |k| {
        let (start, (dxp, pp)) = (k * rows, (dx_out, part_out));
        let len = rows.min(x.len() - start);
        // SAFETY: chunk k alone writes dx[start..start + len] and its own partial sums.
        let (dx, acc) = unsafe { (std::slice::from_raw_parts_mut(dxp.0.add(start), len), std::slice::from_raw_parts_mut(pp.0.add(k * 2 * d), 2 * d)) };
        wide(
            #[inline(always)]
            || layer_norm_grad_rows(&x[start..start + len], w, &g[start..start + len], eps, dx, acc),
        );
    });
    sums.fill(0.0);
    for p in partial.chunks_exact(2 * d) {
        for (s, v) in sums.iter_mut().zip(p) {
            *s += v;
        }
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let y = layer_norm_fwd(slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?, self.eps);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = w.dim(0)?;
        let rows = x.elem_count() / d;
        // One pass gives all three: rows of dx, then dw, then db.
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &LayerNormGrad { eps: self.eps })?;
        let dx = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
        let dw = packed.narrow(0, rows, 1)?.reshape(d)?;
        let db = packed.narrow(0, rows + 1, 1)?.reshape(d)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

impl CustomOp3 for LayerNormGrad {
    fn name(&self) -> &'static str {
        "fused-layer-norm-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let w = slice(s2, l2, self.name())?;
        let d = w.len();
        let mut out = vec![0f32; x.len() + 2 * d];
        let (dx, sums) = out.split_at_mut(x.len());
        layer_norm_bwd(x, w, slice(s3, l3, self.name())?, self.eps, dx, sums);
        let n = x.len() / d;
        Ok((CpuStorage::F32(out), Shape::from((n + 2, d))))
    }
}

/// Layer normalisation over the last dimension.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    if !x.device().is_cpu() {
        return layer_norm_composed(x, w, b, eps);
    }
    x.contiguous()?.apply_op3(w, b, LayerNormOp { eps: eps as f32 })
}

/// The same from candle's (differentiable) operations.
pub fn layer_norm_composed(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(candle_core::D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(candle_core::D::Minus1)?;
    centred.broadcast_div(&(var + eps)?.sqrt()?)?.broadcast_mul(w)?.broadcast_add(b)
}

struct Linear;

/// `dst [m, n] = a [m, k] · b [k, n]` (`+=` when `accumulate`), the rows of `dst` split
/// between candle's worker threads: they spin between operations, where gemm's own rayon
/// threads would have to be woken for every product.
fn matmul_into(dst: &mut [f32], (m, n, k): (usize, usize, usize), a: Mat, b: Mat, accumulate: bool) {
    assert_eq!(dst.len(), m * n, "matmul_into: destination of the wrong size");
    // At least 32 rows a part: below that the split costs more than it gains.
    let parts = candle_core::utils::get_num_threads().min(m.div_ceil(32)).max(1);
    let rows = m.div_ceil(parts);
    let out = Shared(dst.as_mut_ptr());
    par_items(parts, |p| {
        let (start, o) = (p * rows, out);
        if start < m {
            // SAFETY: part p alone writes rows start.. of dst; a's rows start.. exist.
            unsafe { gemm_raw(o.0.add(start * n), n, (rows.min(m - start), n, k), a.rows_from(start), b, accumulate) };
        }
    });
}

/// A row-major `[rows, cols]` matrix.
fn rows_of(x: &[f32], cols: usize) -> Mat {
    Mat(x.as_ptr(), cols, 1)
}

/// `x W + b` for row-major `x [m, k]`, `w [k, n]`: the bias rows, then `y += x W`.
fn linear_fwd(x: &[f32], w: &[f32], b: &[f32]) -> Vec<f32> {
    let n = b.len();
    let k = w.len() / n;
    let m = x.len() / k;
    let mut y = Vec::with_capacity(m * n);
    for _ in 0..m {
        y.extend_from_slice(b);
    }
    matmul_into(&mut y, (m, n, k), rows_of(x, k), rows_of(w, n), true);
    y
}

/// The linear layer's gradients given `g [m, n]` at its output: `dx [m, k]` into `dx`, `dw
/// [k, n]` into `dw` and `db [n]` into `db`.
fn linear_bwd(x: &[f32], w: &[f32], g: &[f32], dx: &mut [f32], dw: &mut [f32], db: &mut [f32]) {
    let n = db.len();
    let k = w.len() / n;
    let m = x.len() / k;
    matmul_into(dx, (m, k, n), rows_of(g, n), rows_of(w, n).t(), false);
    matmul_into(dw, (k, n, m), rows_of(x, k).t(), rows_of(g, n), false);
    column_sums_into(g, db);
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "fused-linear"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let w = slice(s2, l2, self.name())?;
        let b = slice(s3, l3, self.name())?;
        let (&[k, n], Some(&input)) = (l2.dims(), l1.dims().last()) else {
            return Err(candle_core::Error::Msg(format!("linear takes a [in, out] weight, got {:?}", l2.dims())));
        };
        if input != k || b.len() != n {
            return Err(candle_core::Error::Msg(format!("linear: input {:?}, weight {:?}, bias {:?} do not fit", l1.dims(), l2.dims(), l3.dims())));
        }
        let y = linear_fwd(x, w, b);
        let mut dims = l1.dims().to_vec();
        *dims.last_mut().expect("checked above") = n;
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // One buffer: dx, then dw, then db.
        let all = x.apply_op3_no_bwd(w, &grad.contiguous()?, &LinearGrad)?;
        let (nx, nw) = (x.elem_count(), w.elem_count());
        let dx = all.narrow(0, 0, nx)?.reshape(x.shape())?;
        let dw = all.narrow(0, nx, nw)?.reshape(w.shape())?;
        let db = all.narrow(0, nx + nw, b.elem_count())?.reshape(b.shape())?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// The gradients of [`Linear`] from `x`, `w` and the output's gradient, packed.
struct LinearGrad;

impl CustomOp3 for LinearGrad {
    fn name(&self) -> &'static str {
        "fused-linear-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w, g) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
        let n = *l2.dims().last().unwrap_or(&1);
        let mut all = vec![0f32; x.len() + w.len() + n];
        let (dx, rest) = all.split_at_mut(x.len());
        let (dw, db) = rest.split_at_mut(w.len());
        linear_bwd(x, w, g, dx, dw, db);
        let len = all.len();
        Ok((CpuStorage::F32(all), Shape::from(len)))
    }
}

/// [`Linear`] followed by a ReLU, applied in place: one node, and a backward that masks the
/// gradient in one pass (candle's ReLU backward takes six over fresh tensors).
struct LinearRelu;

/// `g ∘ (y > 0)`: the gradient through a ReLU whose output is `y`.
struct ReluMask;

impl CustomOp3 for LinearRelu {
    fn name(&self) -> &'static str {
        "fused-linear-relu"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (storage, shape) = Linear.cpu_fwd(s1, l1, s2, l2, s3, l3)?;
        let CpuStorage::F32(mut y) = storage else { unreachable!("linear gives f32") };
        par_chunks(&mut y, 16_384, |_, y| {
            for v in y {
                *v = v.max(0.0);
            }
        });
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = res.apply_op2_no_bwd(&grad.contiguous()?, &ReluMask)?;
        Linear.bwd(x, w, b, res, &g)
    }
}

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "fused-relu-mask"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let y = slice(s1, l1, self.name())?;
        let mut g = slice(s2, l2, self.name())?.to_vec();
        par_chunks(&mut g, 16_384, |k, g| {
            for (g, &y) in g.iter_mut().zip(&y[k * 16_384..]) {
                if y <= 0.0 {
                    *g = 0.0;
                }
            }
        });
        Ok((CpuStorage::F32(g), l1.shape().clone()))
    }
}

/// `relu(x W + b)`, as [`linear`].
pub fn linear_relu(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !x.device().is_cpu() {
        return linear_composed(x, w, b)?.relu();
    }
    x.contiguous()?.apply_op3(w, b, LinearRelu)
}

/// `x W + b` over the last dimension of `x` (`W` stored `[in, out]`): one graph node where
/// reshapes, a matrix product and a bias addition would be four, each with its own gradient
/// buffer to allocate, zero and add into in candle's backward.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !x.device().is_cpu() {
        return linear_composed(x, w, b);
    }
    x.contiguous()?.apply_op3(w, b, Linear)
}

/// The same from candle's (differentiable) operations.
pub fn linear_composed(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (k, n) = w.dims2()?;
    let mut dims = x.dims().to_vec();
    *dims.last_mut().ok_or_else(|| candle_core::Error::Msg("linear takes at least 1-D input".into()))? = n;
    x.reshape(((), k))?.matmul(w)?.broadcast_add(b)?.reshape(dims)
}

/// Sums of the `out.len()`-wide rows of `g`, written into `out`.
fn column_sums_into(g: &[f32], out: &mut [f32]) {
    let d = out.len();
    out.fill(0.0);
    for g in g.chunks(chunk_rows(d) * d) {
        let mut acc = vec![0f32; d];
        for row in g.chunks_exact(d) {
            for (a, v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
        for (o, v) in out.iter_mut().zip(acc) {
            *o += v;
        }
    }
}

/// Where one sequence of a batch lies in a flat buffer of positions `[N, ·]`: `len` positions
/// from `start`, the first `prefix` of which attend to each other in full (0: causal alone).
/// Padded batches `[B, T, ·]` are `B` spans of `T`; packed ones lie end to end, each as long
/// as it is, so no work goes to padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Span {
    pub start: usize,
    pub len: usize,
    pub prefix: usize,
}

impl Span {
    /// `b` rows of `t` positions; row `r` with `prefix[r]` (empty: causal).
    pub fn padded(b: usize, t: usize, prefix: &[usize]) -> Vec<Span> {
        (0..b).map(|r| Span { start: r * t, len: t, prefix: prefix.get(r).copied().unwrap_or(0) }).collect()
    }

    /// Sequences of `lens` positions end to end; row `r` with `prefix[r]` (empty: causal).
    pub fn packed(lens: &[usize], prefix: &[usize]) -> Vec<Span> {
        let mut start = 0;
        lens.iter()
            .enumerate()
            .map(|(r, &len)| {
                start += len;
                Span { start: start - len, len, prefix: prefix.get(r).copied().unwrap_or(0) }
            })
            .collect()
    }

    /// Refuses spans that leave `n` positions, or whose prefix is longer than they are.
    pub fn check(spans: &[Span], n: usize) -> Result<()> {
        match spans.iter().find(|s| s.start + s.len > n || s.prefix > s.len) {
            Some(s) => Err(candle_core::Error::Msg(format!("the span {s:?} does not fit in {n} positions"))),
            None => Ok(()),
        }
    }
}

/// `prefix`: per batch row, the positions that attend to each other in full (a prefix LM's
/// mask); empty, or 0 for a row, is the causal mask alone.
struct CausalAttention {
    heads: usize,
    prefix: Vec<usize>,
}

struct CausalAttentionGrad {
    heads: usize,
    prefix: Vec<usize>,
}

/// Shapes of packed `qkv` `[B, T, 3d]` for `heads` heads: (B, T, d, head width).
fn attention_dims(l: &Layout, heads: usize) -> Result<(usize, usize, usize, usize)> {
    let &[b, t, three_d] = l.dims() else {
        return Err(candle_core::Error::Msg(format!("causal attention takes qkv [B, T, 3d], got {:?}", l.dims())));
    };
    if three_d % (3 * heads) != 0 {
        return Err(candle_core::Error::Msg(format!("qkv width {three_d} is not 3 × {heads} heads × a head width")));
    }
    Ok((b, t, three_d / 3, three_d / 3 / heads))
}

/// `Σ a·b` in eight independent lanes, so the loop vectorises without reassociating floats
/// behind the compiler's back.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            lanes[k] += x[k] * y[k];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// The largest value, in eight independent lanes (so it vectorises).
#[inline(always)]
fn max_of(a: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let chunks = a.chunks_exact(8);
    let tail = chunks.remainder().iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    for c in chunks {
        for k in 0..8 {
            lanes[k] = lanes[k].max(c[k]);
        }
    }
    lanes.iter().fold(tail, |m, &v| m.max(v))
}

/// `Σ a`, in eight independent lanes.
#[inline(always)]
fn sum_of(a: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let chunks = a.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for k in 0..8 {
            lanes[k] += c[k];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// `p ← softmax(p)`.
#[inline(always)]
fn softmax_in_place(p: &mut [f32]) {
    let max = max_of(p);
    for v in p.iter_mut() {
        *v = fast_exp(*v - max);
    }
    let inv = 1.0 / sum_of(p);
    for v in p.iter_mut() {
        *v *= inv;
    }
}

/// A pointer to an output buffer that the items of a parallel loop write disjoint parts of.
#[derive(Clone, Copy)]
struct Shared(*mut f32);
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}

/// Runs `f(item)` for `items` items on candle's CPU worker pool — the threads its own
/// element-wise operations use, so no second pool competes with them for the two cores.
fn par_items(items: usize, f: impl Fn(usize) + Sync) {
    candle_core::utils::barrier_pool().execute_chunked(items, |range| range.for_each(&f));
}

/// Runs `f` compiled for AVX2 + FMA when the CPU has them (checked once, at run time, so the
/// build stays portable). Pass `#[inline(always)] || ...` calling `#[inline(always)]` kernels, so
/// the loops are compiled inside the AVX2 function.
#[inline(always)]
fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        if *AVX2.get_or_init(|| std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            return unsafe { avx2(f) };
        }
    }
    f()
}

/// Runs `f(k, chunk)` for the `size`-element chunks of `out` on candle's CPU worker pool.
pub(crate) fn par_chunks(out: &mut [f32], size: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let (len, ptr) = (out.len(), Shared(out.as_mut_ptr()));
    par_items(len.div_ceil(size), |k| {
        let start = k * size;
        let p = ptr;
        // SAFETY: chunk k alone covers out[start..start + size].
        f(k, unsafe { std::slice::from_raw_parts_mut(p.0.add(start), size.min(len - start)) });
    });
}

/// A matrix in memory: its first element and its row and column strides.
#[derive(Clone, Copy)]
struct Mat(*const f32, usize, usize);

// SAFETY: a view into a buffer that outlives the parallel loop reading it.
unsafe impl Send for Mat {}
unsafe impl Sync for Mat {}

impl Mat {
    fn t(self) -> Mat {
        Mat(self.0, self.2, self.1)
    }

    /// The same matrix from row `r` on.
    fn rows_from(self, r: usize) -> Mat {
        // SAFETY (of the offset): callers pass r within the matrix.
        Mat(unsafe { self.0.add(r * self.1) }, self.1, self.2)
    }
}

/// `dst [m, n]` (row stride `dst_rs`) `= a [m, k] · b [k, n]` (`+=` when `accumulate`), on
/// this thread.
///
/// SAFETY: every pointer must address the whole matrix its strides describe.
#[inline(always)]
unsafe fn gemm_raw(dst: *mut f32, dst_rs: usize, (m, n, k): (usize, usize, usize), a: Mat, b: Mat, accumulate: bool) {
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            a.0,
            a.2 as isize,
            a.1 as isize,
            b.0,
            b.2 as isize,
            b.1 as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The views of head `h` of the sequence from position `start` in packed `qkv` `[N, 3d]`:
/// Q, K, V `[len, dh]`.
fn head_views(qkv: *const f32, start: usize, h: usize, (d, dh): (usize, usize)) -> [Mat; 3] {
    // SAFETY (of the offsets): start < N and h·dh + 2d < 3d stay inside the buffer.
    let base = unsafe { qkv.add(start * 3 * d + h * dh) };
    [0, 1, 2].map(|k| Mat(unsafe { base.add(k * d) }, 3 * d, 1))
}

/// `S ← softmax(scale · S)` row by row over the keys `0..=i` of `S [rows, T]`, row `r` being
/// query position `i = first + r`, zero past them (the causal mask), or over the first
/// `prefix` keys where `i` is inside them.
#[inline(always)]
fn causal_softmax(s: &mut [f32], t: usize, scale: f32, prefix: usize, first: usize) {
    for (r, row) in s.chunks_exact_mut(t).enumerate() {
        let (seen, masked) = row.split_at_mut((first + r + 1).max(prefix).min(t));
        for v in seen.iter_mut() {
            *v *= scale;
        }
        softmax_in_place(seen);
        masked.fill(0.0);
    }
}

/// Which queries of sequence `s` (number `index`) attention answers: from position `first`
/// of it, `rows` of them, written from output row `out`. Every position (`tail` `None`), or
/// its last `tail` alone, packed `tail` a sequence.
#[inline(always)]
fn queries_of(s: Span, index: usize, tail: Option<usize>) -> (usize, usize, usize) {
    match tail {
        None => (0, s.len, s.start),
        Some(q) => (s.len - q, q, index * q),
    }
}

/// Sequence `item / heads`, head `item % heads` of [`CausalAttention`]: `P = softmax(Q Kᵀ/√dh)`,
/// `Y = P V`, written into `y`.
#[inline(always)]
fn attention_item(qkv: &[f32], y: Shared, item: usize, spans: &[Span], tail: Option<usize>, (heads, d, dh): (usize, usize, usize)) {
    let (s, h) = (spans[item / heads], item % heads);
    let (t, (first, rows, out_row)) = (s.len, queries_of(s, item / heads, tail));
    let [q, k, v] = head_views(qkv.as_ptr(), s.start, h, (d, dh));
    let mut p = vec![0f32; rows * t];
    let out = y;
    // SAFETY: the views lie inside qkv; item (s, h) alone writes head h's columns of s's rows of y.
    unsafe {
        gemm_raw(p.as_mut_ptr(), t, (rows, t, dh), q.rows_from(first), k.t(), false);
        causal_softmax(&mut p, t, 1.0 / (dh as f32).sqrt(), s.prefix, first);
        gemm_raw(out.0.add(out_row * d + h * dh), d, (rows, dh, t), Mat(p.as_ptr(), t, 1), v, false);
    }
}

/// Sequence `item / heads`, head `item % heads` of [`CausalAttentionGrad`]: with `P`
/// recomputed, `dP = dY Vᵀ`, `dS = P ∘ (dP − rowsum(P ∘ dP)) / √dh`, then `dQ = dS K`,
/// `dK = dSᵀ Q`, `dV = Pᵀ dY`, written into `dqkv` `[N, 3d]`.
#[inline(always)]
fn attention_grad_item(qkv: &[f32], dy: &[f32], dqkv: Shared, item: usize, spans: &[Span], tail: Option<usize>, (heads, d, dh): (usize, usize, usize)) {
    let (s, h) = (spans[item / heads], item % heads);
    let (t, (first, rows, out_row)) = (s.len, queries_of(s, item / heads, tail));
    let scale = 1.0 / (dh as f32).sqrt();
    let [q, k, v] = head_views(qkv.as_ptr(), s.start, h, (d, dh));
    let q = q.rows_from(first);
    let dyh = Mat(dy[out_row * d + h * dh..].as_ptr(), d, 1);
    let (mut p, mut ds) = (vec![0f32; rows * t], vec![0f32; rows * t]);
    let [dq, dk, dv] = head_views(dqkv.0, s.start, h, (d, dh));
    // SAFETY: the views lie inside their buffers; item (s, h) alone writes head h's columns of
    // s's rows of dqkv.
    unsafe {
        gemm_raw(p.as_mut_ptr(), t, (rows, t, dh), q, k.t(), false);
        causal_softmax(&mut p, t, scale, s.prefix, first);
        gemm_raw(ds.as_mut_ptr(), t, (rows, t, dh), dyh, v.t(), false);
        for (g, pr) in ds.chunks_exact_mut(t).zip(p.chunks_exact(t)) {
            let row = dot(pr, g);
            for (g, &pj) in g.iter_mut().zip(pr) {
                *g = pj * (*g - row) * scale;
            }
        }
        let (ps, dss) = (Mat(p.as_ptr(), t, 1), Mat(ds.as_ptr(), t, 1));
        gemm_raw(dq.rows_from(first).0 as *mut f32, 3 * d, (rows, dh, t), dss, k, false);
        gemm_raw(dk.0 as *mut f32, 3 * d, (t, dh, rows), dss.t(), q, false);
        gemm_raw(dv.0 as *mut f32, 3 * d, (t, dh, rows), ps.t(), dyh, false);
    }
}

/// Causal attention of packed `qkv [N, 3d]`, one (sequence, head) per item: `[N, d]`
/// (positions no span covers stay zero), or with `tail` the last `tail` positions of each
/// sequence alone, `[spans · tail, d]`.
fn attention_fwd(qkv: &[f32], d: usize, heads: usize, spans: &[Span], tail: Option<usize>) -> Vec<f32> {
    let rows = tail.map_or(qkv.len() / (3 * d), |q| spans.len() * q);
    let mut y = vec![0f32; rows * d];
    let out = Shared(y.as_mut_ptr());
    par_items(spans.len() * heads, |item| {
        wide(
            #[inline(always)]
            || attention_item(qkv, out, item, spans, tail, (heads, d, d / heads)),
        )
    });
    y
}

/// The gradient at `qkv` of [`attention_fwd`], given `dy` at its output.
fn attention_bwd(qkv: &[f32], dy: &[f32], d: usize, heads: usize, spans: &[Span], tail: Option<usize>) -> Vec<f32> {
    let mut dqkv = vec![0f32; qkv.len()];
    let out = Shared(dqkv.as_mut_ptr());
    par_items(spans.len() * heads, |item| {
        wide(
            #[inline(always)]
            || attention_grad_item(qkv, dy, out, item, spans, tail, (heads, d, d / heads)),
        )
    });
    dqkv
}

impl CustomOp1 for CausalAttention {
    fn name(&self) -> &'static str {
        "fused-causal-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, t, d, _) = attention_dims(l, self.heads)?;
        let spans = Span::padded(b, t, &self.prefix);
        Ok((CpuStorage::F32(attention_fwd(slice(s, l, self.name())?, d, self.heads, &spans, None)), Shape::from((b, t, d))))
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(qkv.apply_op2_no_bwd(&grad.contiguous()?, &CausalAttentionGrad { heads: self.heads, prefix: self.prefix.clone() })?))
    }
}

impl CustomOp2 for CausalAttentionGrad {
    fn name(&self) -> &'static str {
        "fused-causal-attention-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, t, d, _) = attention_dims(l1, self.heads)?;
        let spans = Span::padded(b, t, &self.prefix);
        Ok((CpuStorage::F32(attention_bwd(slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, d, self.heads, &spans, None)), l1.shape().clone()))
    }
}

/// GPT-2's causal self-attention core on packed `qkv` `[B, T, 3d]` (queries, keys, values
/// side by side, each `heads` heads wide): `softmax(q kᵀ / √dh + causal mask) v` per head,
/// heads merged back, `[B, T, d]`. One pass each way, with no transposed copies, per-head
/// matrix products or score tensors kept for the backward (the probabilities are recomputed).
pub fn causal_attention(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    prefix_attention(qkv, heads, &[])
}

/// [`causal_attention`] where each batch row's first `prefix[r]` positions attend to each other
/// in full (a prefix LM's mask; empty: causal).
pub fn prefix_attention(qkv: &Tensor, heads: usize, prefix: &[usize]) -> Result<Tensor> {
    check_prefix(qkv, prefix)?;
    if !qkv.device().is_cpu() {
        return prefix_attention_composed(qkv, heads, prefix);
    }
    qkv.contiguous()?.apply_op1(CausalAttention { heads, prefix: prefix.to_vec() })
}

/// Refuses prefix lengths that are not one per row of `x` `[B, T, _]`, each at most `T`.
fn check_prefix(x: &Tensor, prefix: &[usize]) -> Result<()> {
    let (b, t, _) = x.dims3()?;
    if !prefix.is_empty() && (prefix.len() != b || prefix.iter().any(|&p| p > t)) {
        return Err(candle_core::Error::Msg(format!("prefix lengths {prefix:?} for {b} rows of {t} positions")));
    }
    Ok(())
}

/// The same from candle's (differentiable) operations.
pub fn prefix_attention_composed(qkv: &Tensor, heads: usize, prefix: &[usize]) -> Result<Tensor> {
    let (b, t, three_d) = qkv.dims3()?;
    let d = three_d / 3;
    let v = qkv.narrow(candle_core::D::Minus1, 2 * d, d)?.reshape((b, t, heads, d / heads))?.transpose(1, 2)?.contiguous()?;
    attention_weights(qkv, heads, prefix)?.matmul(&v)?.transpose(1, 2)?.reshape((b, t, d))
}

/// The attention weights of [`prefix_attention`], `[B, heads, T, T]` (query, key), for
/// looking into a trained controller.
pub fn attention_weights(qkv: &Tensor, heads: usize, prefix: &[usize]) -> Result<Tensor> {
    check_prefix(qkv, prefix)?;
    let (b, t, three_d) = qkv.dims3()?;
    let (d, dh) = (three_d / 3, three_d / 3 / heads);
    let split = |k: usize| qkv.narrow(candle_core::D::Minus1, k * d, d)?.reshape((b, t, heads, dh))?.transpose(1, 2)?.contiguous();
    let (q, k) = (split(0)?, split(1)?);
    let rows = if prefix.is_empty() { vec![0; b] } else { prefix.to_vec() };
    let mask: Vec<f32> = rows.iter().flat_map(|&p| (0..t * t).map(move |k| if k % t >= (k / t + 1).max(p) { f32::NEG_INFINITY } else { 0.0 })).collect();
    let scores = (q.matmul(&k.t()?)? / (dh as f64).sqrt())?.broadcast_add(&Tensor::from_vec(mask, (b, 1, t, t), qkv.device())?)?;
    crate::nn::softmax(&scores, 3)
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;

    fn rel(a: &Tensor, b: &Tensor) -> f32 {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let num: f32 = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f32>().sqrt();
        let den: f32 = b.iter().map(|y| y * y).sum::<f32>().sqrt().max(1e-12);
        num / den
    }

    fn var(shape: &[usize], scale: f64, seed: u64) -> Var {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|i| (scale * ((i as f64 * 0.731 + seed as f64 * 1.37).sin() * 3.0)) as f32).collect();
        Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
    }

    /// A fixed, varied upstream gradient.
    fn upstream(y: &Tensor) -> Tensor {
        let n = y.elem_count();
        let g: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.37).cos()).collect();
        Tensor::from_vec(g, y.shape(), &Device::Cpu).unwrap()
    }

    #[test]
    fn fast_exp_and_tanh_are_accurate() {
        for k in -8000..8000 {
            let x = k as f32 * 0.01;
            let (e, t) = (fast_exp(x), fast_tanh(x));
            assert!((e - x.exp()).abs() <= 2e-7 * x.exp(), "exp({x}): {e} vs {}", x.exp());
            assert!((t - x.tanh()).abs() <= 3e-7, "tanh({x}): {t} vs {}", x.tanh());
        }
    }

    #[test]
    fn gelu_matches_the_composed_op_and_its_gradient() {
        let x = var(&[97, 531], 1.0, 1);
        let y = gelu(x.as_tensor()).unwrap();
        let reference = x.as_tensor().gelu().unwrap();
        // Several parallel chunks; the approximate tanh costs a relative 1e-6 at most.
        assert!(rel(&y, &reference) < 1e-6, "{}", rel(&y, &reference));
        let g = upstream(&y);
        let a = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let b = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let e = rel(a.get(x.as_tensor()).unwrap(), b.get(x.as_tensor()).unwrap());
        assert!(e < 2e-6, "gradient relative error {e}");
    }

    #[test]
    fn layer_norm_matches_the_composed_op_and_its_gradients() {
        // 750 rows: two parallel chunks whose dw and db partial sums are added up.
        let x = var(&[3, 250, 24], 1.0, 2);
        let w = var(&[24], 0.3, 3);
        let b = var(&[24], 0.2, 4);
        let y = layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap();
        // The reference runs in f64, so the bound measures the fused op's own error.
        let f64_var = |v: &Var| Var::from_tensor(&v.as_tensor().to_dtype(candle_core::DType::F64).unwrap()).unwrap();
        let (x64, w64, b64) = (f64_var(&x), f64_var(&w), f64_var(&b));
        let composed = crate::nn::LayerNorm { weight: w64.as_tensor().clone(), bias: b64.as_tensor().clone(), eps: 1e-5 };
        let reference = composed.composed(x64.as_tensor()).unwrap();
        let to32 = |t: &Tensor| t.to_dtype(candle_core::DType::F32).unwrap();
        assert!(rel(&y, &to32(&reference)) < 1e-6);
        let g = upstream(&y);
        let a = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let r = (reference * g.to_dtype(candle_core::DType::F64).unwrap()).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v, v64) in [("x", &x, &x64), ("w", &w, &w64), ("b", &b, &b64)] {
            let e = rel(a.get(v.as_tensor()).unwrap(), &to32(r.get(v64.as_tensor()).unwrap()));
            assert!(e < 1e-5, "d{name}: {e}");
        }
    }

    #[test]
    fn linear_and_linear_relu_match_the_composed_ops_and_their_gradients() {
        for relu in [false, true] {
            let x = var(&[3, 41, 24], 1.0, 8);
            let w = var(&[24, 19], 0.3, 9);
            let b = var(&[19], 0.5, 10);
            let (x_, w_, b_) = (x.as_tensor(), w.as_tensor(), b.as_tensor());
            let (y, reference) = if relu {
                (linear_relu(x_, w_, b_).unwrap(), linear_composed(x_, w_, b_).unwrap().relu().unwrap())
            } else {
                (linear(x_, w_, b_).unwrap(), linear_composed(x_, w_, b_).unwrap())
            };
            assert_eq!(y.dims(), &[3, 41, 19]);
            assert!(rel(&y, &reference) < 1e-6, "relu {relu}: {}", rel(&y, &reference));
            if relu {
                let zeros = y.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().filter(|&&v| v == 0.0).count();
                assert!(zeros > 100 && zeros < y.elem_count() - 100, "the ReLU should cut some, not all: {zeros}");
            }
            let g = upstream(&y);
            let a = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let r = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
                let e = rel(a.get(v.as_tensor()).unwrap(), r.get(v.as_tensor()).unwrap());
                assert!(e < 1e-6, "relu {relu}: d{name}: {e}");
            }
        }
    }

    #[test]
    fn causal_attention_matches_the_composed_op_and_its_gradient() {
        // Two head widths: one a multiple of the dot product's 8 lanes, one not.
        for (heads, d) in [(4, 64), (3, 15)] {
            let qkv = var(&[3, 11, 3 * d], 1.5, heads as u64);
            let y = causal_attention(qkv.as_tensor(), heads).unwrap();
            let reference = prefix_attention_composed(qkv.as_tensor(), heads, &[]).unwrap();
            assert_eq!(y.dims(), reference.dims());
            assert!(rel(&y, &reference) < 1e-6, "{heads} heads: {}", rel(&y, &reference));
            let g = upstream(&y);
            let a = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let r = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let e = rel(a.get(qkv.as_tensor()).unwrap(), r.get(qkv.as_tensor()).unwrap());
            assert!(e < 1e-5, "{heads} heads: gradient {e}");
        }
    }

    #[test]
    fn prefix_attention_matches_the_composed_op_and_its_gradient() {
        let (heads, d) = (3, 15);
        let prefix = [0, 4, 11];
        let qkv = var(&[3, 11, 3 * d], 1.5, 9);
        let y = prefix_attention(qkv.as_tensor(), heads, &prefix).unwrap();
        let reference = prefix_attention_composed(qkv.as_tensor(), heads, &prefix).unwrap();
        assert!(rel(&y, &reference) < 1e-6, "{}", rel(&y, &reference));
        let g = upstream(&y);
        let a = (y.clone() * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let r = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let e = rel(a.get(qkv.as_tensor()).unwrap(), r.get(qkv.as_tensor()).unwrap());
        assert!(e < 1e-5, "gradient {e}");
        // Row 0 (prefix 0) is causal; row 1's first 4 positions see each other, the rest do not
        // look ahead.
        let causal = causal_attention(qkv.as_tensor(), heads).unwrap();
        let rows = |t: &Tensor, r: usize, from: usize| t.get(r).unwrap().narrow(0, from, 11 - from).unwrap();
        assert!(rel(&rows(&y, 0, 0), &rows(&causal, 0, 0)) < 1e-6);
        assert!(rel(&rows(&y, 1, 4), &rows(&causal, 1, 4)) < 1e-6);
        assert!(rel(&rows(&y, 1, 0).narrow(0, 0, 3).unwrap(), &rows(&causal, 1, 0).narrow(0, 0, 3).unwrap()) > 1e-3);
        let bad = prefix_attention(qkv.as_tensor(), heads, &[0, 12, 1]).unwrap_err().to_string();
        assert!(bad.contains("[0, 12, 1]"), "{bad}");
    }
}

/// The windows of a convolution laid side by side: `[n, h, w, c]` to
/// `[n, h_out, w_out, kh · kw · c]` (window offsets major, channels minor), zeros outside.
#[derive(Debug, Clone, Copy)]
struct Unfold {
    kh: usize,
    kw: usize,
    stride: usize,
    /// Zeros before the first row and column.
    pad_top: usize,
    pad_left: usize,
    h_out: usize,
    w_out: usize,
}

impl Unfold {
    /// Calls `f(input offset, output offset)` for every in-grid element of sample `n`'s windows.
    #[inline]
    fn each(&self, h: usize, w: usize, c: usize, mut f: impl FnMut(usize, usize)) {
        let window = self.kh * self.kw * c;
        for oy in 0..self.h_out {
            for ox in 0..self.w_out {
                let out = (oy * self.w_out + ox) * window;
                for dy in 0..self.kh {
                    let iy = (oy * self.stride + dy) as isize - self.pad_top as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    for dx in 0..self.kw {
                        let ix = (ox * self.stride + dx) as isize - self.pad_left as isize;
                        if ix < 0 || ix >= w as isize {
                            continue;
                        }
                        f((iy as usize * w + ix as usize) * c, out + (dy * self.kw + dx) * c);
                    }
                }
            }
        }
    }
}

struct UnfoldGrad {
    unfold: Unfold,
    dims: [usize; 4],
}

impl CustomOp1 for Unfold {
    fn name(&self) -> &'static str {
        "fused-unfold"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let &[n, h, w, c] = l.dims() else {
            return Err(candle_core::Error::Msg("unfold takes [n, h, w, c]".into()));
        };
        let out_len = self.h_out * self.w_out * self.kh * self.kw * c;
        let mut y = vec![0f32; n * out_len];
        y.chunks_mut(out_len).zip(x.chunks(h * w * c)).for_each(|(y, x)| {
            self.each(h, w, c, |i, o| y[o..o + c].copy_from_slice(&x[i..i + c]));
        });
        Ok((CpuStorage::F32(y), Shape::from((n, self.h_out, self.w_out, self.kh * self.kw * c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (n, h, w, c) = arg.dims4()?;
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&UnfoldGrad { unfold: *self, dims: [n, h, w, c] })?))
    }
}

impl CustomOp1 for UnfoldGrad {
    fn name(&self) -> &'static str {
        "fused-unfold-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = slice(s, l, self.name())?;
        let [n, h, w, c] = self.dims;
        let u = &self.unfold;
        let out_len = u.h_out * u.w_out * u.kh * u.kw * c;
        let mut dx = vec![0f32; n * h * w * c];
        // Each sample scatters into its own slice: no two threads write one element.
        dx.chunks_mut(h * w * c).zip(g.chunks(out_len)).for_each(|(dx, g)| {
            u.each(h, w, c, |i, o| {
                for (d, v) in dx[i..i + c].iter_mut().zip(&g[o..o + c]) {
                    *d += v;
                }
            });
        });
        Ok((CpuStorage::F32(dx), Shape::from((n, h, w, c))))
    }
}

/// A convolution's windows of `x` `[n, h, w, c]` side by side: `kh × kw` windows moved by
/// `stride`, with `pad` zeros (before, after) around each spatial dimension.
pub fn unfold(x: &Tensor, kh: usize, kw: usize, stride: usize, pad_h: (usize, usize), pad_w: (usize, usize)) -> Result<Tensor> {
    let (_, h, w, _) = x.dims4()?;
    let h_out = (h + pad_h.0 + pad_h.1 - kh) / stride + 1;
    let w_out = (w + pad_w.0 + pad_w.1 - kw) / stride + 1;
    x.contiguous()?.apply_op1(Unfold { kh, kw, stride, pad_top: pad_h.0, pad_left: pad_w.0, h_out, w_out })
}

#[cfg(test)]
mod unfold_tests {
    use candle_core::{Device, Tensor, Var};

    use super::unfold;

    /// The unfold by narrowing a padded tensor, window by window (candle's own operations).
    fn reference(x: &Tensor, k: usize, stride: usize, pad: usize) -> Tensor {
        let xp = x.pad_with_zeros(1, pad, pad).unwrap().pad_with_zeros(2, pad, pad).unwrap();
        let (_, hp, wp, _) = xp.dims4().unwrap();
        let (ho, wo) = ((hp - k) / stride + 1, (wp - k) / stride + 1);
        let mut windows = Vec::new();
        for dy in 0..k {
            for dx in 0..k {
                // Rows dy, dy + stride, ...: gather them one by one.
                let rows: Vec<Tensor> = (0..ho).map(|i| xp.narrow(1, dy + i * stride, 1).unwrap()).collect();
                let r = Tensor::cat(&rows, 1).unwrap();
                let cols: Vec<Tensor> = (0..wo).map(|j| r.narrow(2, dx + j * stride, 1).unwrap()).collect();
                windows.push(Tensor::cat(&cols, 2).unwrap());
            }
        }
        Tensor::cat(&windows, 3).unwrap()
    }

    #[test]
    fn unfold_matches_narrowing_and_its_gradient() {
        for (k, stride, pad, size) in [(3, 1, 1, 7), (4, 2, 1, 8), (7, 1, 3, 5), (10, 9, 0, 64)] {
            let n = 2 * 4 * size * size;
            let v: Vec<f32> = (0..n).map(|i| (i as f32 * 0.61).sin()).collect();
            let x = Var::from_tensor(&Tensor::from_vec(v, (2, size, size, 4), &Device::Cpu).unwrap()).unwrap();
            let y = unfold(x.as_tensor(), k, k, stride, (pad, pad), (pad, pad)).unwrap();
            let r = reference(x.as_tensor(), k, stride, pad);
            assert_eq!(y.dims(), r.dims());
            assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), r.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            let g: Vec<f32> = (0..y.elem_count()).map(|i| (i as f32 * 0.37).cos()).collect();
            let g = Tensor::from_vec(g, y.shape(), &Device::Cpu).unwrap();
            let a = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let b = (r * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let (ga, gb) = (a.get(x.as_tensor()).unwrap(), b.get(x.as_tensor()).unwrap());
            let diff = (ga - gb).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "k {k} stride {stride}: {diff}");
        }
    }
}
