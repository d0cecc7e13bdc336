//! Fused operations with their own backward, for the CPU: GELU (tanh form), layer norm, bias
//! addition, and the attention softmax with its scale and causal mask. Each replaces a chain
//! of candle operations whose backward allocates and reduces one step at a time; each is
//! tested against that chain (`tests` below).
//!
//! Inputs are made contiguous first. The loops run on the calling thread: handing them to a
//! second pool next to candle's own (whose workers spin between operations) measured slower
//! on two cores. On other devices (CUDA) each function falls back to candle's operations.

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
    let k = (x * std::f32::consts::LOG2_E).round();
    let r = (x - k * 0.693_145_75) - k * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    p * f32::from_bits(((k as i32 + 127) << 23) as u32)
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

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "fused-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let mut y = vec![0f32; x.len()];
        y.chunks_mut(16_384).zip(x.chunks(16_384)).for_each(|(y, x)| {
            for (y, &x) in y.iter_mut().zip(x) {
                *y = 0.5 * x * (1.0 + fast_tanh(GELU_C * (x + GELU_A * x * x * x)));
            }
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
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
        let x = slice(s1, l1, self.name())?;
        let g = slice(s2, l2, self.name())?;
        let mut dx = vec![0f32; x.len()];
        dx.chunks_mut(16_384).zip(x.chunks(16_384).zip(g.chunks(16_384))).for_each(|(dx, (x, g))| {
            for ((d, &x), &g) in dx.iter_mut().zip(x).zip(g) {
                let t = fast_tanh(GELU_C * (x + GELU_A * x * x * x));
                let du = GELU_C * (1.0 + 3.0 * GELU_A * x * x);
                *d = g * (0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du);
            }
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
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

/// Mean and 1/σ of one row.
#[inline]
fn moments(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let w = slice(s2, l2, self.name())?;
        let b = slice(s3, l3, self.name())?;
        let d = w.len();
        let mut y = vec![0f32; x.len()];
        let rows = chunk_rows(d) * d;
        y.chunks_mut(rows).zip(x.chunks(rows)).for_each(|(y, x)| {
            for (y, x) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
                let (mean, rstd) = moments(x, self.eps);
                for k in 0..d {
                    y[k] = (x[k] - mean) * rstd * w[k] + b[k];
                }
            }
        });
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
        let g = slice(s3, l3, self.name())?;
        let d = w.len();
        let n = x.len() / d;
        let mut out = vec![0f32; x.len() + 2 * d];
        let (dx, sums) = out.split_at_mut(x.len());
        let rows = chunk_rows(d) * d;
        // Per chunk of rows: dx, and partial sums of dw and db, added up at the end.
        let partial: Vec<Vec<f32>> = dx
            .chunks_mut(rows)
            .zip(x.chunks(rows).zip(g.chunks(rows)))
            .map(|(dx, (x, g))| {
                let mut acc = vec![0f32; 2 * d];
                let mut gw = vec![0f32; d];
                for ((dx, x), g) in dx.chunks_exact_mut(d).zip(x.chunks_exact(d)).zip(g.chunks_exact(d)) {
                    let (mean, rstd) = moments(x, self.eps);
                    let (mut sum_gw, mut sum_gw_xhat) = (0f32, 0f32);
                    for k in 0..d {
                        let xhat = (x[k] - mean) * rstd;
                        gw[k] = g[k] * w[k];
                        sum_gw += gw[k];
                        sum_gw_xhat += gw[k] * xhat;
                        acc[k] += g[k] * xhat;
                        acc[d + k] += g[k];
                    }
                    let (m1, m2) = (sum_gw / d as f32, sum_gw_xhat / d as f32);
                    for k in 0..d {
                        let xhat = (x[k] - mean) * rstd;
                        dx[k] = rstd * (gw[k] - m1 - xhat * m2);
                    }
                }
                acc
            })
            .collect();
        for p in partial {
            for (s, v) in sums.iter_mut().zip(p) {
                *s += v;
            }
        }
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

struct AddBias;
struct ColumnSums;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "fused-add-bias"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let b = slice(s2, l2, self.name())?;
        let d = b.len();
        let mut y = x.to_vec();
        y.chunks_mut(chunk_rows(d) * d).for_each(|y| {
            for row in y.chunks_exact_mut(d) {
                for (v, b) in row.iter_mut().zip(b) {
                    *v += b;
                }
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let db = grad.contiguous()?.apply_op1_no_bwd(&ColumnSums)?.reshape(b.shape())?;
        Ok((Some(grad.clone()), Some(db)))
    }
}

/// Sums over every dimension but the last.
impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "fused-column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = slice(s, l, self.name())?;
        let d = *l.dims().last().unwrap_or(&1);
        let partial: Vec<Vec<f32>> = g
            .chunks(chunk_rows(d) * d)
            .map(|g| {
                let mut acc = vec![0f32; d];
                for row in g.chunks_exact(d) {
                    for (a, v) in acc.iter_mut().zip(row) {
                        *a += v;
                    }
                }
                acc
            })
            .collect();
        let mut out = vec![0f32; d];
        for p in partial {
            for (o, v) in out.iter_mut().zip(p) {
                *o += v;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(d)))
    }
}

/// `x + b` with `b` broadcast over every dimension but the last.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !x.device().is_cpu() {
        return x.broadcast_add(b);
    }
    x.contiguous()?.apply_op2(&b.contiguous()?, AddBias)
}

struct AttentionSoftmax {
    scale: f32,
    causal: bool,
}

struct AttentionSoftmaxGrad {
    scale: f32,
}

impl CustomOp1 for AttentionSoftmax {
    fn name(&self) -> &'static str {
        "fused-attention-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let dims = l.dims();
        let t = dims[dims.len() - 1];
        let q = dims[dims.len() - 2];
        let mut y = vec![0f32; x.len()];
        y.chunks_mut(q * t).zip(x.chunks(q * t)).for_each(|(y, x)| {
            for i in 0..q {
                let (yr, xr) = (&mut y[i * t..(i + 1) * t], &x[i * t..(i + 1) * t]);
                // Causal: query i sees keys 0..=i (queries and keys are the same positions).
                let n = if self.causal { i + 1 } else { t };
                let max = xr[..n].iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) * self.scale;
                let mut sum = 0f32;
                for j in 0..n {
                    let e = fast_exp(xr[j] * self.scale - max);
                    yr[j] = e;
                    sum += e;
                }
                let inv = 1.0 / sum;
                for v in &mut yr[..n] {
                    *v *= inv;
                }
            }
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad.contiguous()?, &AttentionSoftmaxGrad { scale: self.scale })?))
    }
}

impl CustomOp2 for AttentionSoftmaxGrad {
    fn name(&self) -> &'static str {
        "fused-attention-softmax-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let y = slice(s1, l1, self.name())?;
        let g = slice(s2, l2, self.name())?;
        let t = *l1.dims().last().unwrap_or(&1);
        let mut dx = vec![0f32; y.len()];
        dx.chunks_mut(chunk_rows(t) * t).zip(y.chunks(chunk_rows(t) * t).zip(g.chunks(chunk_rows(t) * t))).for_each(
            |(dx, (y, g))| {
                for ((dx, y), g) in dx.chunks_exact_mut(t).zip(y.chunks_exact(t)).zip(g.chunks_exact(t)) {
                    let dot: f32 = y.iter().zip(g).map(|(a, b)| a * b).sum();
                    for k in 0..t {
                        dx[k] = self.scale * y[k] * (g[k] - dot);
                    }
                }
            },
        );
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// `softmax(scale · x)` over the last dimension of attention scores `[..., T, T]`, with keys
/// after the query masked out when `causal`.
pub fn attention_softmax(x: &Tensor, scale: f64, causal: bool) -> Result<Tensor> {
    if !x.device().is_cpu() {
        let t = x.dim(candle_core::D::Minus1)?;
        let mut y = (x * scale)?;
        if causal {
            let mask: Vec<f32> = (0..t * t).map(|k| if k % t > k / t { f32::NEG_INFINITY } else { 0.0 }).collect();
            y = y.broadcast_add(&Tensor::from_vec(mask, (t, t), x.device())?)?;
        }
        return crate::nn::softmax(&y, y.rank() - 1);
    }
    x.contiguous()?.apply_op1(AttentionSoftmax { scale: scale as f32, causal })
}

#[cfg(test)]
mod tests {
    use candle_core::{D, Device, Var};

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
        let x = var(&[37, 53], 1.0, 1);
        let y = gelu(x.as_tensor()).unwrap();
        let reference = x.as_tensor().gelu().unwrap();
        // The approximate tanh costs a relative 1e-6 at most.
        assert!(rel(&y, &reference) < 1e-6, "{}", rel(&y, &reference));
        let g = upstream(&y);
        let a = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let b = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let e = rel(a.get(x.as_tensor()).unwrap(), b.get(x.as_tensor()).unwrap());
        assert!(e < 2e-6, "gradient relative error {e}");
    }

    #[test]
    fn layer_norm_matches_the_composed_op_and_its_gradients() {
        let x = var(&[3, 17, 24], 1.0, 2);
        let w = var(&[24], 0.3, 3);
        let b = var(&[24], 0.2, 4);
        let y = layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap();
        let composed = crate::nn::LayerNorm { weight: w.as_tensor().clone(), bias: b.as_tensor().clone(), eps: 1e-5 };
        let reference = composed.composed(x.as_tensor()).unwrap();
        assert!(rel(&y, &reference) < 1e-5);
        let g = upstream(&y);
        let a = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let r = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
            let e = rel(a.get(v.as_tensor()).unwrap(), r.get(v.as_tensor()).unwrap());
            assert!(e < 1e-5, "d{name}: {e}");
        }
    }

    #[test]
    fn bias_addition_matches_broadcast_add_and_its_gradients() {
        let x = var(&[5, 7, 11], 1.0, 5);
        let b = var(&[11], 1.0, 6);
        let y = add_bias(x.as_tensor(), b.as_tensor()).unwrap();
        let reference = x.as_tensor().broadcast_add(b.as_tensor()).unwrap();
        assert!(rel(&y, &reference) < 1e-7);
        let g = upstream(&y);
        let a = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let r = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &b] {
            assert!(rel(a.get(v.as_tensor()).unwrap(), r.get(v.as_tensor()).unwrap()) < 1e-6);
        }
    }

    #[test]
    fn attention_softmax_matches_masked_scaled_softmax_and_its_gradient() {
        let t = 9;
        let x = var(&[2, 3, t, t], 2.0, 7);
        let scale = 0.35;
        let mask: Vec<f32> = (0..t * t).map(|k| if k % t > k / t { f32::NEG_INFINITY } else { 0.0 }).collect();
        let mask = Tensor::from_vec(mask, (t, t), &Device::Cpu).unwrap();
        for causal in [true, false] {
            let y = attention_softmax(x.as_tensor(), scale, causal).unwrap();
            let scaled = (x.as_tensor() * scale).unwrap();
            let masked = if causal { scaled.broadcast_add(&mask).unwrap() } else { scaled };
            let reference = crate::nn::softmax(&masked, 3).unwrap();
            assert!(rel(&y, &reference) < 1e-6, "causal {causal}: {}", rel(&y, &reference));
            let g = upstream(&y);
            let a = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let r = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let e = rel(a.get(x.as_tensor()).unwrap(), r.get(x.as_tensor()).unwrap());
            assert!(e < 1e-5, "causal {causal}: gradient {e}");
        }
        let _ = D::Minus1;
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
        for (k, stride, pad, size) in [(3, 1, 1, 7), (4, 2, 1, 8), (7, 1, 3, 5)] {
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
