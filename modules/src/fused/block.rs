//! A whole GPT-2 block as one operation with its own backward:
//! `x₁ = x + attn(ln₁(x))`, `z = x₁ + mlp(ln₂(x₁))`. Inside it the kernels of the single fused
//! operations run on plain buffers, and the backward adds every gradient into its own buffer
//! in place; candle sees one node per block instead of a dozen, each of which would cost a
//! zeroed gradient tensor and an addition in its backward.
//!
//! The parameters enter packed (flattened and concatenated in [`Gpt2Block::PARAMS`] order), so
//! candle's own backward of that concatenation hands each parameter its gradient.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use super::{Span, attention_bwd, attention_fwd, gelu_bwd, gelu_fwd, layer_norm_bwd, layer_norm_fwd, linear_bwd, linear_fwd, slice};

/// The sizes of a block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gpt2Block {
    pub d: usize,
    pub inner: usize,
    pub heads: usize,
    pub eps: f32,
}

/// What the forward keeps for the backward: `ln1` and `qkv` of the `N` positions, the rest of
/// the `M` positions the block answers for (all, or each sequence's tail).
struct Saved {
    ln1: Vec<f32>,
    qkv: Vec<f32>,
    y: Vec<f32>,
    x1: Vec<f32>,
    ln2: Vec<f32>,
    u: Vec<f32>,
    h: Vec<f32>,
}

impl Gpt2Block {
    /// Hugging Face's parameter names within `h.N`, in packing order.
    pub const PARAMS: [&'static str; 12] = [
        "ln_1.weight",
        "ln_1.bias",
        "attn.c_attn.weight",
        "attn.c_attn.bias",
        "attn.c_proj.weight",
        "attn.c_proj.bias",
        "ln_2.weight",
        "ln_2.bias",
        "mlp.c_fc.weight",
        "mlp.c_fc.bias",
        "mlp.c_proj.weight",
        "mlp.c_proj.bias",
    ];

    /// Element counts of the parameters, in [`Self::PARAMS`] order.
    fn sizes(&self) -> [usize; 12] {
        let (d, i) = (self.d, self.inner);
        [d, d, d * 3 * d, 3 * d, d * d, d, d, d, d * i, i, i * d, d]
    }

    /// The parameters' slices of a packed buffer.
    fn split<'a>(&self, packed: &'a [f32]) -> Result<[&'a [f32]; 12]> {
        let sizes = self.sizes();
        let total: usize = sizes.iter().sum();
        if packed.len() != total {
            return Err(candle_core::Error::Msg(format!(
                "a GPT-2 block of d {} and inner {} takes {total} packed parameters, got {}",
                self.d,
                self.inner,
                packed.len()
            )));
        }
        let mut at = 0;
        Ok(sizes.map(|n| {
            at += n;
            &packed[at - n..at]
        }))
    }

    /// The forward on `x` `[N, d]` (flat) holding the sequences `spans`, returning the output
    /// (with `tail`, of each sequence's last `tail` positions alone) and what the backward needs.
    fn run(&self, x: &[f32], p: &[&[f32]; 12], spans: &[Span], tail: Option<usize>) -> (Vec<f32>, Saved) {
        let ln1 = layer_norm_fwd(x, p[0], p[1], self.eps);
        let qkv = linear_fwd(&ln1, p[2], p[3]);
        let y = attention_fwd(&qkv, self.d, self.heads, spans, tail);
        let mut x1 = linear_fwd(&y, p[4], p[5]);
        add_residual(&mut x1, x, spans, tail, self.d);
        let ln2 = layer_norm_fwd(&x1, p[6], p[7], self.eps);
        let u = linear_fwd(&ln2, p[8], p[9]);
        let h = gelu_fwd(&u);
        let mut z = linear_fwd(&h, p[10], p[11]);
        z.iter_mut().zip(&x1).for_each(|(a, b)| *a += b);
        (z, Saved { ln1, qkv, y, x1, ln2, u, h })
    }
}

/// `answered += all` at the positions the block answers for: every one, or with `tail` the
/// last `tail` of each sequence (rows `d` wide), which `answered` holds packed.
fn add_residual(answered: &mut [f32], all: &[f32], spans: &[Span], tail: Option<usize>, d: usize) {
    let Some(q) = tail else {
        return answered.iter_mut().zip(all).for_each(|(a, b)| *a += b);
    };
    for (k, s) in spans.iter().enumerate() {
        let from = &all[(s.start + s.len - q) * d..(s.start + s.len) * d];
        answered[k * q * d..(k + 1) * q * d].iter_mut().zip(from).for_each(|(a, b)| *a += b);
    }
}

/// `all += answered` at the positions [`add_residual`] reads: the residual's gradient.
fn add_residual_grad(all: &mut [f32], answered: &[f32], spans: &[Span], tail: Option<usize>, d: usize) {
    let Some(q) = tail else {
        return all.iter_mut().zip(answered).for_each(|(a, b)| *a += b);
    };
    for (k, s) in spans.iter().enumerate() {
        let to = &mut all[(s.start + s.len - q) * d..(s.start + s.len) * d];
        to.iter_mut().zip(&answered[k * q * d..(k + 1) * q * d]).for_each(|(a, b)| *a += b);
    }
}

/// The operation: a block and, once the forward has run, what it saved.
struct BlockOp {
    block: Gpt2Block,
    /// The sequences of the input's positions.
    spans: Vec<Span>,
    /// Only the last `tail` positions of each sequence wanted.
    tail: Option<usize>,
    saved: Mutex<Option<Saved>>,
    keep: bool,
}

/// The backward: `dx` then the packed parameter gradients, one flat buffer.
struct BlockGrad<'a> {
    op: &'a BlockOp,
}

/// The positions `N` of an input `[.., d]`.
fn positions_of(l: &Layout, d: usize) -> Result<usize> {
    match l.dims().last() {
        Some(&w) if w == d => Ok(l.shape().elem_count() / d),
        _ => Err(candle_core::Error::Msg(format!("a GPT-2 block of width {d} takes [.., {d}], got {:?}", l.dims()))),
    }
}

impl CustomOp2 for BlockOp {
    fn name(&self) -> &'static str {
        "fused-gpt2-block"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let p = self.block.split(slice(s2, l2, self.name())?)?;
        Span::check(&self.spans, positions_of(l1, self.block.d)?)?;
        let (z, saved) = self.block.run(x, &p, &self.spans, self.tail);
        if self.keep {
            *self.saved.lock().expect("not poisoned") = Some(saved);
        }
        let shape = match self.tail {
            None => l1.shape().clone(),
            Some(q) => Shape::from((self.spans.len() * q, self.block.d)),
        };
        Ok((CpuStorage::F32(z), shape))
    }

    fn bwd(&self, x: &Tensor, packed: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let all = x.apply_op3_no_bwd(packed, &grad.contiguous()?, &BlockGrad { op: self })?;
        let n = x.elem_count();
        Ok((Some(all.narrow(0, 0, n)?.reshape(x.shape())?), Some(all.narrow(0, n, packed.elem_count())?)))
    }
}

impl candle_core::CustomOp3 for BlockGrad<'_> {
    fn name(&self) -> &'static str {
        "fused-gpt2-block-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let blk = self.op.block;
        let x = slice(s1, l1, self.name())?;
        let p = blk.split(slice(s2, l2, self.name())?)?;
        let dz = slice(s3, l3, self.name())?;
        Span::check(&self.op.spans, positions_of(l1, blk.d)?)?;
        // The forward's buffers, or the forward again when it did not keep them.
        let s = match self.op.saved.lock().expect("not poisoned").take() {
            Some(s) => s,
            None => blk.run(x, &p, &self.op.spans, self.op.tail).1,
        };
        let sizes = blk.sizes();
        let mut out = vec![0f32; x.len() + sizes.iter().sum::<usize>()];
        let (dx, rest) = out.split_at_mut(x.len());
        let mut grads: Vec<&mut [f32]> = Vec::with_capacity(12);
        let mut rest = rest;
        for n in sizes {
            let (g, r) = rest.split_at_mut(n);
            grads.push(g);
            rest = r;
        }
        let [g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11]: [&mut [f32]; 12] = grads.try_into().expect("twelve");
        let rows = dz.len() / blk.d;
        // z = x₁ + h W₁₀ + b₁₁.
        let mut dh = vec![0f32; rows * blk.inner];
        linear_bwd(&s.h, p[10], dz, &mut dh, g10, g11);
        let du = gelu_bwd(&s.u, &dh);
        let mut dln2 = vec![0f32; rows * blk.d];
        linear_bwd(&s.ln2, p[8], &du, &mut dln2, g8, g9);
        let mut dx1 = vec![0f32; rows * blk.d];
        let mut sums = vec![0f32; 2 * blk.d];
        layer_norm_bwd(&s.x1, p[6], &dln2, blk.eps, &mut dx1, &mut sums);
        g6.copy_from_slice(&sums[..blk.d]);
        g7.copy_from_slice(&sums[blk.d..]);
        dx1.iter_mut().zip(dz).for_each(|(a, b)| *a += b);
        // x₁ = x + y W₄ + b₅, y = attention(qkv), qkv = ln₁(x) W₂ + b₃.
        let mut dy = vec![0f32; rows * blk.d];
        linear_bwd(&s.y, p[4], &dx1, &mut dy, g4, g5);
        let dqkv = attention_bwd(&s.qkv, &dy, blk.d, blk.heads, &self.op.spans, self.op.tail);
        let mut dln1 = vec![0f32; x.len()];
        linear_bwd(&s.ln1, p[2], &dqkv, &mut dln1, g2, g3);
        layer_norm_bwd(x, p[0], &dln1, blk.eps, dx, &mut sums);
        g0.copy_from_slice(&sums[..blk.d]);
        g1.copy_from_slice(&sums[blk.d..]);
        add_residual_grad(dx, &dx1, &self.op.spans, self.op.tail, blk.d);
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

/// The block on `x` `[.., d]`, whose positions hold the sequences `spans` (padded
/// [`Span::padded`] or packed [`Span::packed`]), with `params` in [`Gpt2Block::PARAMS`] order.
/// With `tail`, the output is the last `tail` positions of each sequence alone, `[spans ·
/// tail, d]`: past attention, the block runs on those alone (a last block whose other
/// outputs nothing reads). CPU only: the controller composes candle's operations on other
/// devices.
pub fn gpt2_block(x: &Tensor, params: &[&Tensor; 12], block: Gpt2Block, spans: &[Span], tail: Option<usize>) -> Result<Tensor> {
    Span::check(spans, x.elem_count() / block.d.max(1))?;
    if let Some(q) = tail
        && let Some(s) = spans.iter().find(|s| s.len < q)
    {
        return Err(candle_core::Error::Msg(format!("the span {s:?} is shorter than the tail of {q} positions")));
    }
    let flat = params.iter().map(|p| p.flatten_all()).collect::<Result<Vec<_>>>()?;
    let packed = Tensor::cat(&flat, 0)?;
    // Keep the activations only when a backward may follow.
    let keep = x.track_op() || packed.track_op();
    x.contiguous()?.apply_op2(&packed, BlockOp { block, spans: spans.to_vec(), tail, saved: Mutex::new(None), keep })
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;
    use crate::fused::{gelu, layer_norm, linear, prefix_attention};

    fn var(shape: &[usize], scale: f32, seed: usize) -> Var {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|i| scale * ((i * 7 + seed * 13) as f32 * 0.618).sin()).collect();
        Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
    }

    fn rel(a: &Tensor, b: &Tensor) -> f32 {
        let (a, b) = (a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let num: f32 = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt();
        num / b.iter().map(|y| y * y).sum::<f32>().sqrt().max(1e-12)
    }

    /// A block with widths that are no multiples of the vector lanes, and its parameters, each
    /// drawn at `scale(k)` from seed `seed + k`.
    fn block_and_params(scale: impl Fn(usize, &[usize]) -> f32, seed: usize) -> (Gpt2Block, Vec<Var>) {
        let block = Gpt2Block { d: 24, inner: 40, heads: 3, eps: 1e-5 };
        let (d, i) = (block.d, block.inner);
        let shapes: [Vec<usize>; 12] =
            [vec![d], vec![d], vec![d, 3 * d], vec![3 * d], vec![d, d], vec![d], vec![d], vec![d], vec![d, i], vec![i], vec![i, d], vec![d]];
        (block, shapes.iter().enumerate().map(|(k, s)| var(s, scale(k, s), seed + k)).collect())
    }

    #[test]
    fn the_block_matches_its_single_operations_and_their_gradients() {
        let (block, params) = block_and_params(|k, s| if s.len() == 1 && k % 2 == 0 && k != 4 { 1.0 } else { 0.3 }, 1);
        let d = block.d;
        let p: Vec<&Tensor> = params.iter().map(|v| v.as_tensor()).collect();
        let x = var(&[2, 7, d], 1.0, 20);
        let prefix = [5, 0];
        let z = gpt2_block(x.as_tensor(), &p.clone().try_into().unwrap(), block, &Span::padded(2, 7, &prefix), None).unwrap();
        let xt = x.as_tensor();
        let a = linear(&prefix_attention(&linear(&layer_norm(xt, p[0], p[1], 1e-5).unwrap(), p[2], p[3]).unwrap(), 3, &prefix).unwrap(), p[4], p[5]).unwrap();
        let x1 = (xt + a).unwrap();
        let m = linear(&gelu(&linear(&layer_norm(&x1, p[6], p[7], 1e-5).unwrap(), p[8], p[9]).unwrap()).unwrap(), p[10], p[11]).unwrap();
        let reference = (x1 + m).unwrap();
        assert!(rel(&z, &reference) < 1e-6, "output: {}", rel(&z, &reference));
        let g: Vec<f32> = (0..z.elem_count()).map(|k| (k as f32 * 0.37).cos()).collect();
        let g = Tensor::from_vec(g, z.shape(), &Device::Cpu).unwrap();
        let ours = (z * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let theirs = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let e = rel(ours.get(xt).unwrap(), theirs.get(xt).unwrap());
        assert!(e < 1e-5, "dx: {e}");
        for (name, v) in Gpt2Block::PARAMS.iter().zip(&params) {
            let e = rel(ours.get(v.as_tensor()).unwrap(), theirs.get(v.as_tensor()).unwrap());
            assert!(e < 1e-5, "d {name}: {e}");
        }
    }

    #[test]
    fn packed_sequences_give_what_their_padded_rows_give_and_the_same_gradients() {
        let (block, params) = block_and_params(|_, _| 0.4, 3);
        let d = block.d;
        let p: [&Tensor; 12] = params.iter().map(|v| v.as_tensor()).collect::<Vec<_>>().try_into().unwrap();
        let (lens, prefix, t) = ([7usize, 3, 5], [5usize, 0, 2], 7);
        let padded = var(&[3, t, d], 1.0, 30);
        // The packed input holds each padded row's first lens[r] positions, end to end.
        let keep: Vec<u32> = lens.iter().enumerate().flat_map(|(r, &n)| (0..n).map(move |k| (r * t + k) as u32)).collect();
        let keep = Tensor::new(keep.as_slice(), &Device::Cpu).unwrap();
        let packed = Var::from_tensor(&padded.as_tensor().reshape((3 * t, d)).unwrap().index_select(&keep, 0).unwrap()).unwrap();
        let z_padded = gpt2_block(padded.as_tensor(), &p, block, &Span::padded(3, t, &prefix), None).unwrap().reshape((3 * t, d)).unwrap();
        let z_packed = gpt2_block(packed.as_tensor(), &p, block, &Span::packed(&lens, &prefix), None).unwrap();
        let z_kept = z_padded.index_select(&keep, 0).unwrap();
        assert!(rel(&z_packed, &z_kept) < 1e-6, "output: {}", rel(&z_packed, &z_kept));
        // A loss on the kept positions alone: padding gets no gradient, so the parameters' match.
        let g: Vec<f32> = (0..z_packed.elem_count()).map(|k| (k as f32 * 0.29).sin()).collect();
        let g = Tensor::from_vec(g, z_packed.shape(), &Device::Cpu).unwrap();
        let ours = (z_packed * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let theirs = (z_kept * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let dx_kept = theirs.get(padded.as_tensor()).unwrap().reshape((3 * t, d)).unwrap().index_select(&keep, 0).unwrap();
        let e = rel(ours.get(packed.as_tensor()).unwrap(), &dx_kept);
        assert!(e < 1e-5, "dx: {e}");
        for (name, v) in Gpt2Block::PARAMS.iter().zip(&params) {
            let e = rel(ours.get(v.as_tensor()).unwrap(), theirs.get(v.as_tensor()).unwrap());
            assert!(e < 1e-5, "d {name}: {e}");
        }
        let bad = gpt2_block(packed.as_tensor(), &p, block, &Span::packed(&[7, 3, 6], &prefix), None).unwrap_err().to_string();
        assert!(bad.contains("does not fit in 15 positions"), "{bad}");
    }

    #[test]
    fn a_block_asked_for_the_tails_gives_the_full_block_s_last_positions_and_the_same_gradients() {
        let (block, params) = block_and_params(|_, _| 0.4, 5);
        let d = block.d;
        let p: [&Tensor; 12] = params.iter().map(|v| v.as_tensor()).collect::<Vec<_>>().try_into().unwrap();
        let (lens, prefix, q) = ([7usize, 3, 5], [5usize, 0, 2], 2);
        let spans = Span::packed(&lens, &prefix);
        let x = var(&[15, d], 1.0, 40);
        let tails: Vec<u32> = spans.iter().flat_map(|s| (s.start + s.len - q..s.start + s.len).map(|k| k as u32)).collect();
        let tails = Tensor::new(tails.as_slice(), &Device::Cpu).unwrap();
        let full = gpt2_block(x.as_tensor(), &p, block, &spans, None).unwrap().index_select(&tails, 0).unwrap();
        let tail = gpt2_block(x.as_tensor(), &p, block, &spans, Some(q)).unwrap();
        assert_eq!(tail.dims(), &[3 * q, d]);
        assert!(rel(&tail, &full) < 1e-6, "output: {}", rel(&tail, &full));
        let g: Vec<f32> = (0..tail.elem_count()).map(|k| (k as f32 * 0.41).cos()).collect();
        let g = Tensor::from_vec(g, tail.shape(), &Device::Cpu).unwrap();
        let ours = (tail * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let theirs = (full * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let e = rel(ours.get(x.as_tensor()).unwrap(), theirs.get(x.as_tensor()).unwrap());
        assert!(e < 1e-5, "dx: {e}");
        for (name, v) in Gpt2Block::PARAMS.iter().zip(&params) {
            let e = rel(ours.get(v.as_tensor()).unwrap(), theirs.get(v.as_tensor()).unwrap());
            // The products run in other shapes, and ln_1's small gradients sum terms that
            // cancel: float noise reaches a few 1e-5 of them.
            assert!(e < 1e-4, "d {name}: {e}");
        }
        let bad = gpt2_block(x.as_tensor(), &p, block, &spans, Some(4)).unwrap_err().to_string();
        assert!(bad.contains("shorter than the tail of 4"), "{bad}");
    }
}
